"""How much of the filtered GDAS `M_c * D` (Eq. 19-20) differs from target to target: the
fraction of its variance, over a fold's windows, that one level per future step explains, and
that one map per step shared by every target explains. Near 1, the interaction network passes
`Encode_c` nearly the same input for everyone; the scene's other agents then matter little.
The same for `D` (Eq. 17-18) before the mask. One pass per window. Torch-free.

    python3 scripts/gdas_spread.py weights/visionnet-compact-zara1.safetensors zara1 --split val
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
from visionnet_ref.weights_file import forward_windows  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("weights")
    ap.add_argument("fold", help="eth, hotel, univ, zara1, zara2 or general")
    ap.add_argument("--split", default="val", choices=["train", "val", "test"])
    ap.add_argument("--stride", type=int, default=10)
    ap.add_argument("--data", type=Path, default=REPO / "data" / "eth_ucy")
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()
    model = vp.Model(args.weights, threads=args.threads)
    d, md = [], []
    for _, _, out in forward_windows(model, fold_files(args.data, args.fold, args.split), args.stride):
        d.append(out["gdas"])
        md.append(out["gdas"] * out["mask"])
    if not d:
        raise SystemExit(f"no windows at stride {args.stride}")
    print(f"{args.fold} {args.split}, stride {args.stride}, {sum(len(x) for x in d)} targets")
    print("| map | variance | explained by one level per step | by one map per step | step levels |")
    print("|---|---|---|---|---|")
    for name, parts in (("D", d), ("M_c * D", md)):
        a = np.concatenate(parts).astype(np.float64)
        total = a.var()
        level = a.mean(axis=(0, 2, 3), keepdims=True)
        shared = a.mean(axis=0, keepdims=True)
        levels = ", ".join(f"{x:.2f}" for x in level.ravel())
        print(f"| {name} | {total:.3g} | {1 - ((a - level) ** 2).mean() / total:.3f} | "
              f"{1 - ((a - shared) ** 2).mean() / total:.3f} | {levels} |")


if __name__ == "__main__":
    main()
