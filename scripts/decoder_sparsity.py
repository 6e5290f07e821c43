"""How much of the decoders' work a sparse kernel could skip: the zeros of each decoder
layer's ReLU output (the next layer's input), as a fraction of all values, of all positions
(zero in every channel), of 4x4 tiles (zero in every channel and cell) and of channels (zero
over the whole batch). Runs the PyTorch reference on rasters made by the engine; needs torch.

    python3 scripts/decoder_sparsity.py weights/visionnet-compact-zara1.safetensors zara1 test
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "training"))
from visionnet_ref.data import Batches, load_windows  # noqa: E402
from visionnet_ref.export import load  # noqa: E402
from visionnet_ref.splits import fold_files  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("weights")
    ap.add_argument("fold", help="eth, hotel, univ, zara1, zara2 or general")
    ap.add_argument("split", choices=["train", "val", "test"])
    ap.add_argument("--data", type=Path, default=REPO / "data" / "eth_ucy")
    ap.add_argument("--stride", type=int, default=40, help="window stride (default 40)")
    ap.add_argument("--targets", type=int, default=64, help="targets in the batch (default 64)")
    args = ap.parse_args()
    torch.set_num_threads(1)

    model, _ = load(args.weights)
    cfg = model.cfg
    windows = load_windows(fold_files(args.data, args.fold, args.split), cfg.t_obs, cfg.t_pred, args.stride,
                           cfg.width)
    _, _, batch = next(Batches(windows, json.loads(cfg.to_json()), args.targets, 0).epoch(0))

    acts: dict[str, torch.Tensor] = {}
    for name, module in model.named_modules():
        if "decode" in name and name.rsplit(".", 1)[-1].startswith("deconv"):
            module.register_forward_hook(lambda m, i, o, name=name: acts.__setitem__(name, torch.relu(o)))
    with torch.inference_mode():
        model(batch["ogm"], batch["features"], batch["basic_dis"], batch["noise_dis"], batch["pair_target"],
              batch["self_pair"])

    print(f"{'layer (ReLU output)':36s} {'shape':>18s} {'values':>7s} {'positions':>9s} {'4x4 tiles':>9s} "
          f"{'channels':>8s}")
    for name, a in acts.items():
        n, c, h, w = a.shape
        tiles = a.amax(1).reshape(n, h // 4, 4, w // 4, 4).amax((2, 4))
        dead = int((a.amax((0, 2, 3)) == 0).sum())
        print(f"{name:36s} {str(tuple(a.shape)):>18s} {(a == 0).float().mean():7.3f} "
              f"{(a.amax(1) == 0).float().mean():9.3f} {(tiles == 0).float().mean():9.3f} {dead:>4d}/{c:<3d}")


if __name__ == "__main__":
    main()
