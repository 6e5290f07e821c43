"""Train VisionNet on an ETH/UCY fold (or `general`: all folds' distinct train files).

    python3 -m visionnet_ref.train --fold zara1 --epochs 2 --stride 4 \
        --out weights/visionnet-compact-zara1.safetensors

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
from .losses import losses
from .model import VisionNet
from .splits import fold_files, val_data_dir

REPO = Path(__file__).resolve().parents[2]


PAUSED = 75  # exit status of a run paused by --max-minutes (EX_TEMPFAIL: run again to go on)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=REPO / "data" / "eth_ucy")
    ap.add_argument("--fold", required=True, help="eth, hotel, univ, zara1, zara2 or general")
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
    return ap.parse_args(argv)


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


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.scale < 1.0:
        raise SystemExit(f"--scale {args.scale}: must be at least 1")
    if not 0.0 <= args.ema < 1.0:
        raise SystemExit(f"--ema {args.ema}: must be in [0, 1)")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    cfg = preset(args.preset, alpha=args.alpha, beta=args.beta, lambda_ce=args.lambda_ce,
                 use_basic_dis=not args.no_basic_dis, use_noise_dis=not args.no_noise_dis,
                 future_frame=args.future_frame, future_anchor=args.future_anchor)
    config = json.loads(cfg.to_json())
    run_dir = args.run_dir or REPO / "training" / "runs" / f"{args.preset}-{args.fold}"
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = run_dir / "last.pt"

    train_files = fold_files(args.data, args.fold, "train")
    val_files = fold_files(args.data, args.fold, "val")
    windows = load_windows(train_files, cfg.t_obs, cfg.t_pred, args.stride, cfg.width)
    val_dir = val_data_dir(run_dir, val_files)
    batches = Batches(windows, config, args.batch, args.seed, flip=args.flip, reverse=args.reverse,
                      scale=args.scale)
    n_targets = sum(len(w["agent_ids"]) for w in windows)
    per_epoch = (n_targets + args.batch - 1) // args.batch
    total_batches = int(round(args.epochs * per_epoch))
    print(f"{args.fold}: {len(train_files)} train files, {len(windows)} windows, {n_targets} targets at stride "
          f"{args.stride}; {per_epoch} batches/epoch, {total_batches} to run", file=sys.stderr)

    model = VisionNet(cfg)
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

    def training_meta(extra=None):
        return {
            "trained": True, "dataset": "eth_ucy", "fold": args.fold, "preset": args.preset,
            "epochs": round(state["step"] / per_epoch, 3), "batches": state["step"], "batch": args.batch,
            "window_stride": args.stride, "lr": args.lr, "lr_final": args.lr_final, "seed": args.seed,
            "flip": args.flip, "reverse": args.reverse,
            **({"scale": args.scale} if args.scale != 1.0 else {}),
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

    sums: dict[str, float] = {}
    count = [0]

    def running():
        return {k: v / max(count[0], 1) for k, v in sums.items()}

    model.train()
    t_start, t_ckpt = time.time(), time.time()
    elapsed0 = state["elapsed_s"]
    progress = Progress(total_batches, state["step"])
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
            out = model(batch["ogm"], batch["features"], batch["basic_dis"], batch["noise_dis"],
                        batch["pair_target"], batch["self_pair"])
            loss = losses(out, batch["ogm_gt"], batch["valid"], cfg, args.lambda_sa,
                          ogm_gt_d=batch.get("ogm_gt_d"))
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
            for name, v in loss.items():
                sums[name] = sums.get(name, 0.0) + float(v.detach())
            count[0] += 1
            state["step"] += 1
            state["elapsed_s"] = elapsed0 + time.time() - t_start
            progress.show(state["step"] - 1, f"loss {running()['total']:.3f}")
            at_epoch_end = state["step"] % per_epoch == 0 or state["step"] == total_batches
            if at_epoch_end or (args.val_every and state["step"] % args.val_every == 0):
                run_validation()
                sums.clear()
                count[0] = 0
            if time.time() - t_ckpt > args.checkpoint_minutes * 60:
                save_checkpoint()
                t_ckpt = time.time()
            if args.max_minutes is not None and time.time() - t_start > args.max_minutes * 60:
                save_checkpoint()
                print(f"\npaused at batch {state['step']} of {total_batches}; go on with --resume", file=sys.stderr)
                return PAUSED
    save_checkpoint()
    best = state["best"]
    print(f"\ndone: best val ADE {best['val_ade']:.3f} FDE {best['val_fde']:.3f} at {best['epoch']} epochs -> "
          f"{args.out}", file=sys.stderr)
    (run_dir / "result.json").write_text(json.dumps({"best": best, "args": dataclasses.asdict(cfg)}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
