"""Train VisionNet on an ETH/UCY fold (or `general`: all folds' distinct train files), or on
any folder of tracks files.

    python3 -m visionnet_ref.train --fold zara1 --epochs 2 --stride 4 \
        --out weights/visionnet-compact-zara1.safetensors
    python3 -m visionnet_ref.train --data DIR --out W     # DIR/train/ and DIR/val/
    python3 -m visionnet_ref.train --data DIR --val-fraction 0.2 --out W
    python3 -m visionnet_ref.train --fold zara1 --ray-workers 2 --out W   # data parallel on Ray

Without `--fold`, `--data DIR` names a folder of tracks files (searched recursively): its
`train/` and `val/`, or with `--val-fraction F` all its files, a fraction F of them (drawn with
`--seed`) held out for validation.

`--ray-workers N` trains data-parallel on Ray Train (`TorchTrainer`, PyTorch DDP: gloo on CPUs,
NCCL where every worker has a GPU): each global batch of `--batch` targets is split between the
N workers, gradients are averaged, and worker 0 validates, writes the checkpoints and exports,
to the same files as a single process (`--resume` reads them either way). Without
`--ray-address` a local Ray instance is started; `--ray-address auto` (or `ray://HOST:PORT`)
joins a cluster, whose nodes then need the same code, data paths and run folder.

Adam on `L + lambda_ce L_ce` (SPEC §6). After every epoch (and every `--val-every` batches)
the model is evaluated on the fold's `val/` split by the Rust engine (`visionnet_py.evaluate`),
and the best by ADE is exported to `--out`. A checkpoint is written every
`--checkpoint-minutes` to `--run-dir`; `--resume` goes on from it; `--max-minutes` pauses a run
cleanly (checkpoint written; exit status 75) so that long trainings spread over several sessions.
`--resume` with a larger `--epochs` takes a run on past its end: the cosine schedule is then
recomputed over the new length (a warm restart), recorded as `extended` in the metadata, and
the file is exported again only when val beats the run's best so far.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

import torch
import visionnet_py as vp

from .config import preset
from .data import Batches, load_windows
from .export import export
from .export import load as load_weights
from .losses import losses
from .model import VisionNet
from .splits import fold_files, folder_split, val_data_dir

REPO = Path(__file__).resolve().parents[2]


PAUSED = 75  # exit status of a run paused by --max-minutes (EX_TEMPFAIL: run again to go on)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=REPO / "data" / "eth_ucy")
    ap.add_argument("--fold", default=None,
                    help="eth, hotel, univ, zara1, zara2 or general (the folds of --data); without it, --data "
                         "is a folder with train/ and val/, or see --val-fraction")
    ap.add_argument("--val-fraction", type=float, default=None,
                    help="without --fold: hold out this fraction of the files under --data for validation")
    ap.add_argument("--preset", default="compact", choices=["compact", "paper"])
    ap.add_argument("--epochs", type=float, default=1.0, help="may be fractional")
    ap.add_argument("--batch", type=int, default=16, help="targets per batch")
    ap.add_argument("--stride", type=int, default=4, help="training window stride in frames")
    ap.add_argument("--val-stride", type=int, default=5, help="validation window stride")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--lr-final", type=float, default=None, help="cosine decay to this rate (off by default)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--alpha", type=float, default=1.0)
    ap.add_argument("--beta", type=float, default=0.1)
    ap.add_argument("--lambda-ce", type=float, default=1.0)
    ap.add_argument("--lambda-sa", type=float, default=0.0,
                    help="weight of the training-only soft-argmax displacement term L_sa (metres)")
    ap.add_argument("--future-frame", default="target", choices=["target", "constant_velocity"],
                    help="frame of the predicted maps: the target frame (SPEC §3) or moved on by the "
                         "last observed step each future step, so the network learns the deviation "
                         "from constant velocity")
    ap.add_argument("--future-anchor", type=float, default=None,
                    help="fraction of the predicted maps' grid behind their origin (default: the "
                         "preset's anchor; 0.5 centres it)")
    ap.add_argument("--turn-standing", type=float, default=0.0, metavar="V",
                    help="give agents whose last observed speed is below V m/s a random heading in "
                         "every batch (0: off)")
    ap.add_argument("--truth-power", type=float, default=1.0, metavar="K",
                    help="raise the ground-truth OGMs to this power in L_ce (training only): a blob of "
                         "1/sqrt(K) cells instead of SPEC's one cell")
    ap.add_argument("--cv-prior", type=float, default=None, metavar="G",
                    help="add the constant-velocity prior to the logits, its spread growing by G metres "
                         "per future step (format_version 4; docs/DESIGN.md)")
    ap.add_argument("--init", type=Path, default=None, metavar="WEIGHTS",
                    help="start from this weights file's parameters (fine-tuning; its architecture must be "
                         "the preset's) instead of a fresh initialisation")
    ap.add_argument("--no-basic-dis", action="store_true")
    ap.add_argument("--no-noise-dis", action="store_true")
    ap.add_argument("--flip", action="store_true", help="mirror half the batches (y -> -y)")
    ap.add_argument("--reverse", action="store_true", help="play half the batches backwards in time")
    ap.add_argument("--scale", type=float, default=1.0,
                    help="multiply each batch's positions (so its speeds) by a factor drawn log-uniformly "
                         "in [1/S, S] (1: off)")
    ap.add_argument("--ema", type=float, default=0.0,
                    help="validate and export an exponential moving average of the weights with this "
                         "decay per batch, e.g. 0.995 (0: off)")
    ap.add_argument("--snapshots", action="store_true",
                    help="also export the scored weights at every validation to RUN_DIR/snapshots/"
                         "epoch-N.safetensors (with --ema also the raw weights, epoch-N-raw); the inputs "
                         "of visionnet_ref.soup")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--val-every", type=int, default=0, help="also validate every N batches")
    ap.add_argument("--checkpoint-minutes", type=float, default=5.0)
    ap.add_argument("--max-minutes", type=float, default=None, help="pause (checkpoint and exit) after this long")
    ap.add_argument("--run-dir", type=Path, default=None, help="default training/runs/<preset>-<fold>")
    ap.add_argument("--out", type=Path, required=True, help="weights file of the best model on val")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--ray-workers", type=int, default=None,
                    help="train data-parallel on this many Ray Train workers (each with --threads threads)")
    ap.add_argument("--ray-address", default=None,
                    help="with --ray-workers: the Ray cluster to join (auto, ray://HOST:PORT); default: a local one")
    args = ap.parse_args(argv)
    if args.fold is not None and args.val_fraction is not None:
        ap.error("--val-fraction: only without --fold (a fold has its own val/)")
    if args.ray_workers is not None and args.ray_workers < 1:
        ap.error("--ray-workers: must be at least 1")
    return args


def _without_ray(argv: list[str]) -> list[str]:
    """`argv` without `--ray-workers` and `--ray-address` (and their values)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a in ("--ray-workers", "--ray-address"):
            skip = True
        elif not a.startswith(("--ray-workers=", "--ray-address=")):
            out.append(a)
    return out


def _ray_worker(config: dict) -> None:
    """The loop of one Ray Train worker: this module's `main`, in data-parallel mode."""
    import ray.train

    code = main(config["argv"], distributed=True)
    # Every worker ends at the same batch (a pause is worker 0's decision, broadcast); worker
    # 0's exit status is the run's.
    if ray.train.get_context().get_world_rank() == 0:
        Path(config["exit_file"]).write_text(str(code))


def run_on_ray(args, argv: list[str]) -> int:
    """Runs `main` on `args.ray_workers` Ray Train workers (DDP) and waits for them."""
    import ray
    from ray.train import RunConfig, ScalingConfig
    from ray.train.torch import TorchConfig, TorchTrainer

    training_dir = str(Path(__file__).resolve().parents[1])
    path = os.pathsep.join(p for p in (training_dir, os.environ.get("PYTHONPATH")) if p)
    env = {"env_vars": {"PYTHONPATH": path}}
    if not ray.is_initialized():
        ray.init(address=args.ray_address, runtime_env=env, log_to_driver=True,
                 **({} if args.ray_address else {"include_dashboard": False}))
    gpu = ray.cluster_resources().get("GPU", 0) >= args.ray_workers
    run_dir = (args.run_dir or default_run_dir(args)).resolve()
    run_dir.mkdir(parents=True, exist_ok=True)
    exit_file = run_dir / "ray" / "exit"
    exit_file.parent.mkdir(parents=True, exist_ok=True)
    exit_file.unlink(missing_ok=True)
    trainer = TorchTrainer(
        _ray_worker,
        train_loop_config={"argv": _without_ray(argv), "exit_file": str(exit_file)},
        torch_config=TorchConfig(backend="nccl" if gpu else "gloo"),
        scaling_config=ScalingConfig(num_workers=args.ray_workers, use_gpu=gpu,
                                     resources_per_worker={"CPU": args.threads}),
        run_config=RunConfig(name="train", storage_path=str(run_dir / "ray"), worker_runtime_env=env),
    )
    result = trainer.fit()
    if result.error is not None:
        raise result.error
    return int(exit_file.read_text())


def default_run_dir(args) -> Path:
    name = args.fold if args.fold is not None else args.data.resolve().name
    return REPO / "training" / "runs" / f"{args.preset}-{name}"


def validate(model: VisionNet, run_dir: Path, val_dir: tuple[Path, str], stride: int, threads: int, training: dict):
    # The engine scores the exported file; export reads the state_dict, which does not depend
    # on the module's train/eval mode, so the model is left in its mode.
    with tempfile.NamedTemporaryFile(suffix=".safetensors", dir=run_dir, delete=False) as tmp:
        path = Path(tmp.name)
    try:
        export(model, path, training)
        # The val files are cut from the training scenes by construction: the evaluator's
        # "not a held-out result" warning is expected here and would only repeat every time.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            report = vp.evaluate(str(val_dir[0]), val_dir[1], model="visionnet", weights=str(path),
                                 stride=stride, threads=threads)
    finally:
        path.unlink(missing_ok=True)
    return report["overall"]


class Progress:
    def __init__(self, total: int, start: int):
        self.total, self.start_k, self.t0 = total, start, time.time()

    def show(self, k: int, text: str):
        done = k + 1 - self.start_k
        rate = done / max(time.time() - self.t0, 1e-9)
        eta = (self.total - k - 1) / max(rate, 1e-9)
        bar = "#" * int(30 * (k + 1) / self.total)
        sys.stderr.write(f"\r[{bar:<30}] {k + 1}/{self.total} {rate:.2f} batch/s eta {eta / 60:.1f} min {text}")
        sys.stderr.flush()


def main(argv=None, distributed: bool = False) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    if args.ray_workers is not None and not distributed:
        return run_on_ray(args, argv)
    rank, world, device = 0, 1, torch.device("cpu")
    if distributed:
        import ray.train
        import ray.train.torch
        import torch.distributed as dist

        rank, world = dist.get_rank(), dist.get_world_size()
        device = ray.train.torch.get_device()
    lead = rank == 0
    if args.scale < 1.0:
        raise SystemExit(f"--scale {args.scale}: must be at least 1")
    if not 0.0 <= args.ema < 1.0:
        raise SystemExit(f"--ema {args.ema}: must be in [0, 1)")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    cfg = preset(args.preset, alpha=args.alpha, beta=args.beta, lambda_ce=args.lambda_ce,
                 use_basic_dis=not args.no_basic_dis, use_noise_dis=not args.no_noise_dis,
                 future_frame=args.future_frame, future_anchor=args.future_anchor, cv_prior=args.cv_prior)
    config = json.loads(cfg.to_json())
    run_dir = args.run_dir or default_run_dir(args)
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = run_dir / "last.pt"

    if args.fold is not None:
        train_files = fold_files(args.data, args.fold, "train")
        val_files = fold_files(args.data, args.fold, "val")
    else:
        train_files, val_files = folder_split(args.data, args.val_fraction, args.seed)
    windows = load_windows(train_files, cfg.t_obs, cfg.t_pred, args.stride, cfg.width)
    val_dir = val_data_dir(run_dir, val_files) if lead else None
    batches = Batches(windows, config, args.batch, args.seed, flip=args.flip, reverse=args.reverse,
                      scale=args.scale, shard=(rank, world), turn_standing=args.turn_standing)
    n_targets = sum(len(w["agent_ids"]) for w in windows)
    per_epoch = (n_targets + args.batch - 1) // args.batch
    total_batches = int(round(args.epochs * per_epoch))
    if lead:
        print(f"{args.fold or args.data}: {len(train_files)} train files, {len(windows)} windows, {n_targets} "
              f"targets at stride {args.stride}; {per_epoch} batches/epoch, {total_batches} to run"
              + (f", on {world} workers" if distributed else ""), file=sys.stderr)

    model = VisionNet(cfg)
    if args.init is not None:
        start, _meta = load_weights(args.init)
        try:
            model.load_state_dict(start.state_dict())
        except RuntimeError as e:
            raise SystemExit(f"--init {args.init}: its parameters do not fit the {args.preset} preset: {e}") from e
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    state = {"step": 0, "best": None, "history": [], "elapsed_s": 0.0}
    ck = None
    if args.resume and ckpt_path.exists():
        ck = torch.load(ckpt_path, weights_only=False)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optim"])
        state = ck["state"]
        torch.set_rng_state(ck["rng"])
        before = ck.get("args", {}).get("epochs")
        if before is not None and args.epochs > before:
            # A finished (or paused) run taken on to a new length: the cosine schedule is
            # recomputed over the new total from here on (a warm restart when it had ended).
            state.setdefault("extended", []).append(
                {"from_epochs": before, "to_epochs": args.epochs, "at_batch": state["step"]})
        if lead:
            print(f"resumed at batch {state['step']} of {total_batches}", file=sys.stderr)
    # The averaged model (--ema) is what validation scores and export writes. A run taken on
    # with --ema from a checkpoint without one starts the average at the checkpoint's weights.
    ema = copy.deepcopy(model).eval() if args.ema > 0 else None
    if ema is not None:
        if ck is not None and "ema" in ck:
            ema.load_state_dict(ck["ema"])
        else:
            state.setdefault("ema_from_batch", state["step"])
    scored = ema if ema is not None else model
    # What runs the batches: the model itself, or under DDP the model wrapped (the same
    # parameters, so `model` is what is checkpointed and exported, under the same names).
    net = model
    if distributed:
        net = ray.train.torch.prepare_model(model)

    def training_meta(extra=None):
        return {
            "trained": True, "dataset": "eth_ucy" if args.fold is not None else str(args.data),
            "fold": args.fold, "preset": args.preset,
            **({"workers": world} if distributed else {}),
            "epochs": round(state["step"] / per_epoch, 3), "batches": state["step"], "batch": args.batch,
            "window_stride": args.stride, "lr": args.lr, "lr_final": args.lr_final, "seed": args.seed,
            "flip": args.flip, "reverse": args.reverse,
            **({"scale": args.scale} if args.scale != 1.0 else {}),
            **({"truth_power": args.truth_power} if args.truth_power != 1.0 else {}),
            **({"turn_standing": args.turn_standing} if args.turn_standing else {}),
            **({"ema": args.ema, "ema_from_batch": state.get("ema_from_batch", 0)} if args.ema else {}),
            "objective": f"{cfg.alpha} L_r + {cfg.beta} L_d + {cfg.lambda_ce} L_ce"
                         + (f" + {args.lambda_sa} L_sa" if args.lambda_sa > 0 else ""),
            "train_files": [f.name for f in train_files], "val_files": [f.name for f in val_files],
            "final_losses": state["history"][-1]["losses"] if state["history"] else None,
            "elapsed_s": round(state["elapsed_s"], 1),
            **({"extended": state["extended"]} if state.get("extended") else {}), **(extra or {}),
        }

    def save_checkpoint():
        tmp = ckpt_path.with_suffix(".tmp")
        torch.save({"model": model.state_dict(), "optim": opt.state_dict(), "state": state,
                    **({"ema": ema.state_dict()} if ema is not None else {}),
                    "rng": torch.get_rng_state(), "args": vars(args) | {"data": str(args.data),
                                                                       "out": str(args.out),
                                                                       "run_dir": str(run_dir)}}, tmp)
        os.replace(tmp, ckpt_path)

    def run_validation():
        overall = validate(scored, run_dir, val_dir, args.val_stride, args.threads, training_meta())
        entry = {"step": state["step"], "epoch": round(state["step"] / per_epoch, 3), "val_ade": overall["ade"],
                 "val_fde": overall["fde"], "val_targets": overall["targets"], "losses": running()}
        state["history"].append(entry)
        if args.snapshots:
            # The scored weights (the average with --ema, then also the raw weights beside them).
            snaps = [(scored, "")] + ([(model, "-raw")] if scored is not model else [])
            for net, suffix in snaps:
                meta = {"val_ade": overall["ade"], "val_fde": overall["fde"], "val_stride": args.val_stride}
                if suffix:
                    meta = {"snapshot": "raw weights (val scores are the average's)", **meta}
                export(net, run_dir / "snapshots" / f"epoch-{entry['epoch']:g}{suffix}.safetensors",
                       training_meta(meta))
        best = state["best"]
        improved = best is None or overall["ade"] < best["val_ade"]
        if improved:
            state["best"] = entry
            export(scored, args.out, training_meta({"val_ade": overall["ade"], "val_fde": overall["fde"],
                                                    "val_stride": args.val_stride}))
        sys.stderr.write(f"\nval @ {entry['epoch']} epochs: ADE {overall['ade']:.3f} FDE {overall['fde']:.3f}"
                         f"{' (best, exported)' if improved else ''}\n")
        (run_dir / "history.json").write_text(json.dumps(state["history"], indent=1))
        return entry

    def validate_everywhere():
        """Worker 0 validates, exports and checkpoints; under Ray every worker then reports
        (a barrier), worker 0 with the checkpoint and the val scores."""
        entry = run_validation() if lead else None
        if distributed:
            from ray.train import Checkpoint

            metrics = {"step": state["step"], **({"val_ade": entry["val_ade"]} if entry else {})}
            if lead:
                save_checkpoint()
                with tempfile.TemporaryDirectory() as tmp:
                    os.link(ckpt_path, Path(tmp) / ckpt_path.name)
                    ray.train.report(metrics, checkpoint=Checkpoint.from_directory(tmp))
            else:
                ray.train.report(metrics)

    sums: dict[str, float] = {}
    count = [0]

    def running():
        return {k: v / max(count[0], 1) for k, v in sums.items()}

    def agreed(*flags: bool) -> list[bool]:
        """Worker 0's decisions (timed checkpoints, pauses), the same on every worker."""
        if not distributed:
            return list(flags)
        t = torch.tensor([int(f) for f in flags])
        dist.broadcast(t, 0)
        return [bool(v) for v in t.tolist()]

    model.train()
    t_start, t_ckpt = time.time(), time.time()
    elapsed0 = state["elapsed_s"]
    progress = Progress(total_batches, state["step"]) if lead else None
    while state["step"] < total_batches:
        epoch, start = divmod(state["step"], per_epoch)
        for _k, _, batch in batches.epoch(epoch, start):
            if state["step"] >= total_batches:
                break
            if args.lr_final is not None:
                import math
                frac = state["step"] / max(total_batches - 1, 1)
                lr = args.lr_final + 0.5 * (args.lr - args.lr_final) * (1 + math.cos(math.pi * frac))
                for g in opt.param_groups:
                    g["lr"] = lr
            if device.type != "cpu":
                batch = {k: v.to(device) for k, v in batch.items()}
            out = net(batch["ogm"], batch["features"], batch["basic_dis"], batch["noise_dis"],
                      batch["pair_target"], batch["self_pair"])
            loss = losses(out, batch["ogm_gt"], batch["valid"], cfg, args.lambda_sa,
                          ogm_gt_d=batch.get("ogm_gt_d"), truth_power=args.truth_power)
            opt.zero_grad(set_to_none=True)
            loss["total"].backward()
            opt.step()
            if ema is not None:
                # Parameters averaged, with the decay warmed up from 0.1 (so the initial weights
                # fade out within the first few hundred batches); BatchNorm's running statistics
                # are already averages and are copied (averaging them again would keep the
                # initial variance of 1 in, far above the trained 3e-4 of the first stem).
                t = state["step"] - state.get("ema_from_batch", 0)
                d = min(args.ema, (1 + t) / (10 + t))
                with torch.no_grad():
                    for e, p in zip(ema.parameters(), model.parameters()):
                        e.mul_(d).add_(p.detach(), alpha=1.0 - d)
                    for e, b in zip(ema.buffers(), model.buffers()):
                        e.copy_(b)
            names = list(loss)
            values = torch.stack([loss[n].detach().float() for n in names])
            if distributed:  # the global batch's losses: the mean over workers
                dist.all_reduce(values)
                values = values / world
            for name, v in zip(names, values.tolist()):
                sums[name] = sums.get(name, 0.0) + v
            count[0] += 1
            state["step"] += 1
            state["elapsed_s"] = elapsed0 + time.time() - t_start
            if progress is not None:
                progress.show(state["step"] - 1, f"loss {running()['total']:.3f}")
            at_epoch_end = state["step"] % per_epoch == 0 or state["step"] == total_batches
            if at_epoch_end or (args.val_every and state["step"] % args.val_every == 0):
                validate_everywhere()
                sums.clear()
                count[0] = 0
            checkpoint_due, pause = agreed(
                time.time() - t_ckpt > args.checkpoint_minutes * 60,
                args.max_minutes is not None and time.time() - t_start > args.max_minutes * 60)
            if checkpoint_due:
                if lead:
                    save_checkpoint()
                t_ckpt = time.time()
            if pause:
                if lead:
                    save_checkpoint()
                    print(f"\npaused at batch {state['step']} of {total_batches}; go on with --resume",
                          file=sys.stderr)
                return PAUSED
    if not lead:
        return 0
    save_checkpoint()
    best = state["best"]
    print(f"\ndone: best val ADE {best['val_ade']:.3f} FDE {best['val_fde']:.3f} at {best['epoch']} epochs -> "
          f"{args.out}", file=sys.stderr)
    (run_dir / "result.json").write_text(json.dumps({"best": best, "args": dataclasses.asdict(cfg)}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
