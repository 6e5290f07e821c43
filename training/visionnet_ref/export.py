"""Export a model to the weights file of SPEC §8: the `state_dict` under its own names
(float32; `num_batches_tracked` dropped), with `__metadata__` keys `format`, `format_version`,
`config` and `training`."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from .config import FORMAT_VERSION, Config
from .model import VisionNet


def code_revision() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True, text=True, check=True, cwd=Path(__file__).parent,
        )
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def weight_tensors(model: VisionNet) -> dict[str, torch.Tensor]:
    return {
        k: v.detach().to("cpu", torch.float32).contiguous().clone()
        for k, v in model.state_dict().items()
        if not k.endswith("num_batches_tracked")
    }


def export(model: VisionNet, path: str | Path, training: dict) -> None:
    """Writes `model` to `path`; `training` is stored as the `training` JSON metadata."""
    training = {"code_revision": code_revision(), **training}
    metadata = {
        "format": "visionnet",
        "format_version": str(FORMAT_VERSION),
        "config": model.cfg.to_json(),
        "training": json.dumps(training),
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    save_file(weight_tensors(model), str(path), metadata=metadata)


def load(path: str | Path) -> tuple[VisionNet, dict]:
    """Reads a weights file back into an eval-mode model; returns it and the training metadata."""
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
    if meta.get("format") != "visionnet":
        raise ValueError(f"{path}: not a VisionNet weights file")
    model = VisionNet(Config.from_json(meta["config"]))
    state = load_file(str(path))
    missing, unexpected = model.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.endswith("num_batches_tracked")]
    if missing or unexpected:
        raise ValueError(f"{path}: missing {missing}, unexpected {unexpected}")
    return model.eval(), json.loads(meta.get("training", "{}"))


def export_checkpoint(checkpoint: str | Path, like: str | Path, out: str | Path) -> dict:
    """Writes the weights a training checkpoint (`last.pt`) holds, its averaged weights where it
    has them (`--ema`), with the config and training metadata of `like` (a file the same run
    exported), `epochs`, `batches` and the val scores of the checkpoint's last validation.
    Returns that validation's record."""
    model, training = load(like)
    ck = torch.load(checkpoint, map_location="cpu", weights_only=False)
    key = "ema" if "ema" in ck else "model"
    missing, unexpected = model.load_state_dict(ck[key], strict=False)
    missing = [k for k in missing if not k.endswith("num_batches_tracked")]
    if missing or unexpected:
        raise ValueError(f"{checkpoint}: its {key} weights do not fit {like}'s config: "
                         f"missing {missing}, unexpected {unexpected}")
    history = ck["state"]["history"]
    if not history:
        raise ValueError(f"{checkpoint}: no validation recorded yet")
    last = history[-1]
    training = {k: v for k, v in training.items() if k != "code_revision"}
    snapshot = f"{key} weights of {Path(checkpoint).name} at {last['epoch']} epochs"
    training.update(epochs=last["epoch"], batches=ck["state"]["step"], val_ade=last["val_ade"],
                    val_fde=last["val_fde"], snapshot=snapshot)
    export(model.eval(), out, training)
    return last


def main() -> None:
    import argparse

    from .config import preset

    ap = argparse.ArgumentParser(
        description="Export a randomly initialised VisionNet (untrained), or with --checkpoint the weights a "
                    "training checkpoint holds (its averaged weights where the run used --ema).")
    ap.add_argument("--preset", default="compact", choices=["compact", "paper"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--checkpoint", type=Path, help="a run's last.pt to export")
    ap.add_argument("--like", type=Path, help="with --checkpoint: a weights file the same run exported "
                                              "(config and training metadata are taken from it)")
    ap.add_argument("out")
    args = ap.parse_args()
    if args.checkpoint is not None:
        if args.like is None:
            ap.error("--checkpoint needs --like (a weights file the same run exported)")
        last = export_checkpoint(args.checkpoint, args.like, args.out)
        print(f"wrote {args.out}: {last['epoch']} epochs, val ADE {last['val_ade']:.5f} FDE {last['val_fde']:.5f}")
        return
    torch.manual_seed(args.seed)
    model = VisionNet(preset(args.preset)).eval()
    export(model, args.out, {"trained": False, "dataset": None, "fold": None, "epochs": 0, "seed": args.seed})


if __name__ == "__main__":
    main()
