"""Where a model's error against constant velocity comes from: the displacement along the
target's last heading at the last predicted step, binned by the last observed speed, for the
model, the ground truth and constant velocity (means, metres); then the ADE of the model and
of constant velocity by the same speeds, people standing still (below 0.1 m/s) apart.
Torch-free.

    python3 scripts/along_track.py weights/visionnet-compact-zara1.safetensors zara1 test
    python3 scripts/along_track.py weights/visionnet-compact-zara1.safetensors zara1 val --stride 10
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

BINS = [(0.0, 0.6), (0.6, 1.0), (1.0, 1.4), (1.4, 9.0)]
# The ADE table splits the slowest bin: people standing still, and the rest of it.
ADE_BINS = [(0.0, 0.1), (0.1, 0.6), *BINS[1:]]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("weights")
    ap.add_argument("fold", help="eth, hotel, univ, zara1, zara2 or general")
    ap.add_argument("split", choices=["train", "val", "test"])
    ap.add_argument("--data", type=Path, default=REPO / "data" / "eth_ucy")
    ap.add_argument("--stride", type=int, default=1)
    args = ap.parse_args()
    model = vp.Model(args.weights)
    cfg = model.config
    t_obs, dt = cfg["t_obs"], cfg["dt"]
    rows = []
    for f in fold_files(args.data, args.fold, args.split):
        for win in vp.windows(vp.read_tracks(str(f)), stride=args.stride, default_width=cfg["width"]):
            pos = win["positions"]
            hist = np.ascontiguousarray(pos[:, :t_obs])
            pred = model.predict(hist, win["widths"])
            step = hist[:, -1] - hist[:, -2]
            step_len = np.linalg.norm(step, axis=1)
            heading = np.arctan2(step[:, 1], step[:, 0])
            along = np.stack([np.cos(heading), np.sin(heading)], axis=1)
            horizon = pos.shape[1] - t_obs
            cv = hist[:, -1, None] + step[:, None] * np.arange(1, horizon + 1)[None, :, None]
            future = pos[:, t_obs:]
            rows.append(np.stack([
                step_len / dt,
                np.einsum("ni,ni->n", pred[:, -1] - hist[:, -1], along),
                np.einsum("ni,ni->n", pos[:, -1] - hist[:, -1], along),
                horizon * step_len,
                np.linalg.norm(pred - future, axis=-1).mean(axis=1),
                np.linalg.norm(cv - future, axis=-1).mean(axis=1),
            ], axis=1))
    r = np.concatenate(rows)
    print(f"{args.fold}/{args.split}: {len(r)} targets; displacement along the last heading, last step (m)")
    print("speed m/s   targets   model   truth   constant velocity")
    for lo, hi in BINS:
        s = (r[:, 0] >= lo) & (r[:, 0] < hi)
        if s.any():
            means = "   ".join(f"{r[s, k].mean():5.2f}" for k in (1, 2, 3))
            print(f"{lo:.1f}-{hi:.1f}   {s.sum():7d}   {means}")
    print(f"ADE by last speed (m); overall model {r[:, 4].mean():.4f}, constant velocity {r[:, 5].mean():.4f}")
    print("speed m/s   targets   model   constant velocity   share of the overall difference")
    for lo, hi in ADE_BINS:
        s = (r[:, 0] >= lo) & (r[:, 0] < hi)
        if s.any():
            share = (r[s, 4] - r[s, 5]).sum() / len(r)
            print(f"{lo:.1f}-{hi:.1f}   {s.sum():7d}   {r[s, 4].mean():5.3f}   {r[s, 5].mean():5.3f}   {share:+.4f}")


if __name__ == "__main__":
    main()
