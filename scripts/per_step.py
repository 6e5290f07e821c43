"""Error per future step of one or more weights files beside constant velocity, on the windows
of a fold's split: ADE, FDE, the mean error at steps 1, 2, 3, 6 and 12, and the ADE of people
standing still (last observed speed below 0.1 m/s). One pass, the decoding each file ships
with. With `--by-speed`, also the ADE of each band of last observed speed. Torch-free.

    python3 scripts/per_step.py zara1 val --stride 10 a.safetensors b.safetensors
    python3 scripts/per_step.py univ test --by-speed weights/visionnet-compact-univ.safetensors
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import visionnet_py as vp

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "training"))
from visionnet_ref.splits import fold_files  # noqa: E402

STEPS = (1, 2, 3, 6, 12)
# Bands of last observed speed for `--by-speed`, m/s (the first is `standing_speed`'s 0.1).
SPEED_BANDS = (0.0, 0.1, 0.5, 1.0, 1.5, np.inf)


def errors(predict, files: list[Path], t_obs: int, t_pred: int, stride: int, width: float, dt: float):
    """Per-target, per-step errors `[targets, T]` and each target's last observed speed."""
    errs, speeds = [], []
    for f in files:
        tracks = vp.read_tracks(str(f))
        for win in vp.windows(tracks, t_obs=t_obs, t_pred=t_pred, stride=stride, default_width=width):
            pos = win["positions"]
            history = np.ascontiguousarray(pos[:, :t_obs])
            pred = predict(history, win["widths"])
            errs.append(np.linalg.norm(pred - pos[:, t_obs:], axis=-1))
            speeds.append(np.linalg.norm(history[:, -1] - history[:, -2], axis=-1) / dt)
    if not errs:
        raise SystemExit(f"no windows at stride {stride} in {[str(f) for f in files]}")
    return np.concatenate(errs), np.concatenate(speeds)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("fold", help="eth, hotel, univ, zara1, zara2 or general")
    ap.add_argument("split", choices=["train", "val", "test"])
    ap.add_argument("weights", nargs="+")
    ap.add_argument("--data", type=Path, default=REPO / "data" / "eth_ucy")
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--by-speed", action="store_true", help="also the ADE per band of last observed speed")
    args = ap.parse_args()
    files = fold_files(args.data, args.fold, args.split)
    cfg = vp.Model(args.weights[0]).config
    t_obs, t_pred, dt, width = cfg["t_obs"], cfg["t_pred"], cfg["dt"], cfg["width"]

    def cv(history, _widths):
        step = history[:, -1] - history[:, -2]
        k = np.arange(1, t_pred - t_obs + 1, dtype=np.float64)[None, :, None]
        return history[:, -1:, :] + k * step[:, None, :]

    rows = [("constant velocity", cv)]
    for w in args.weights:
        model = vp.Model(w)
        rows.append((Path(w).name, lambda h, wd, m=model: m.predict(h, wd)))
    header = "| model | ADE | FDE | " + " | ".join(f"step {s}" for s in STEPS) + " | standing ADE |"
    print(f"{args.fold} {args.split}, stride {args.stride}")
    print(header)
    print("|" + "---|" * (4 + len(STEPS)))
    bands = []
    for name, predict in rows:
        e, speed = errors(predict, files, t_obs, t_pred, args.stride, width, dt)
        still = speed < 0.1
        cells = [f"{e.mean():.4f}", f"{e[:, -1].mean():.4f}"] + [f"{e[:, s - 1].mean():.3f}" for s in STEPS]
        cells.append(f"{e[still].mean():.3f} ({int(still.sum())} of {len(e)})")
        print(f"| {name} | " + " | ".join(cells) + " |")
        bands.append((name, e.mean(axis=1), speed))
    if args.by_speed:
        print()
        print("| speed (m/s) | targets | " + " | ".join(name for name, _, _ in bands) + " |")
        print("|" + "---|" * (2 + len(bands)))
        speed = bands[0][2]
        for lo, hi in zip(SPEED_BANDS[:-1], SPEED_BANDS[1:]):
            band = (speed >= lo) & (speed < hi)
            if band.any():
                cells = [f"{ade[band].mean():.4f}" for _, ade, _ in bands]
                print(f"| {lo:.1f}-{hi:.1f} | {int(band.sum())} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
