"""Network parity fixtures for the Rust engine (tests/network_parity.rs).

For each preset: a VisionNet at random init (seed 7), BatchNorm given non-trivial running
statistics and affine parameters, in eval mode; weights quantised to multiples of 2^-6 so the
committed files compress (the arithmetic is still full float32). Inputs are random
rasters of the right sparsity for several agents; outputs are O_hat, D, M_c and the four
losses of SPEC §6.

    python3 training/make_network_fixtures.py        # writes tests/fixtures/network_*.safetensors
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch
from safetensors.torch import save_file

sys.path.insert(0, str(Path(__file__).parent))
from visionnet_ref import VisionNet, preset  # noqa: E402
from visionnet_ref.export import export  # noqa: E402
from visionnet_ref.losses import losses  # noqa: E402

SEED = 7
OUT = Path(__file__).resolve().parent.parent / "tests" / "fixtures"


def blobs(n: int, t: int, g: int, gen: torch.Generator) -> torch.Tensor:
    """Gaussian blobs (sigma 1 cell, < 1e-3 cut) at random cells, one per (row, step)."""
    yy, xx = torch.meshgrid(torch.arange(g) + 0.5, torch.arange(g) + 0.5, indexing="ij")
    centres = torch.rand(n, t, 2, generator=gen) * g
    d2 = (yy - centres[..., 0, None, None]) ** 2 + (xx - centres[..., 1, None, None]) ** 2
    m = torch.exp(-d2 / 2)
    return torch.where(m < 1e-3, torch.zeros_like(m), m)


def boxes(n: int, t: int, g: int, gen: torch.Generator) -> torch.Tensor:
    """Binary rectangles, a stand-in for B-DIS."""
    m = torch.zeros(n, t, g, g)
    for i in range(n):
        for s in range(t):
            h, w = torch.randint(0, g - 6, (2,), generator=gen).tolist()
            dh, dw = torch.randint(1, 6, (2,), generator=gen).tolist()
            m[i, s, h : h + dh, w : w + dw] = 1.0
    return m


def randomise_batchnorm(model: torch.nn.Module, gen: torch.Generator) -> None:
    for mod in model.modules():
        if isinstance(mod, torch.nn.BatchNorm2d):
            c = mod.num_features
            mod.running_mean.copy_(torch.randn(c, generator=gen) * 0.1)
            mod.running_var.copy_(torch.rand(c, generator=gen) + 0.5)
            mod.weight.data.copy_(torch.rand(c, generator=gen) + 0.5)
            mod.bias.data.copy_(torch.randn(c, generator=gen) * 0.1)


def quantise(model: torch.nn.Module) -> None:
    with torch.no_grad():
        for p in list(model.parameters()) + [b for b in model.buffers() if b.dtype.is_floating_point]:
            p.copy_(torch.round(p * 64) / 64)
        for mod in model.modules():
            if isinstance(mod, torch.nn.BatchNorm2d):
                mod.running_var.clamp_(min=0.25)


def make(name: str, pairs_per_target: list[int], **overrides) -> None:
    torch.manual_seed(SEED)
    gen = torch.Generator().manual_seed(SEED)
    cfg = preset(name, **overrides)
    model = VisionNet(cfg)
    randomise_batchnorm(model, gen)
    quantise(model)
    model.eval()

    t, g, n = cfg.t_obs, cfg.grid, len(pairs_per_target)
    pair_target = torch.tensor([i for i, k in enumerate(pairs_per_target) for _ in range(k)])
    p = len(pair_target)
    starts = [sum(pairs_per_target[:i]) for i in range(n)]
    self_pair = torch.tensor([s + (i % k) for i, (s, k) in enumerate(zip(starts, pairs_per_target))])
    inputs = {
        "ogm": blobs(n, t, g, gen),
        "features": torch.randn(p, t, 6, generator=gen),
        "basic_dis": boxes(p, t, g, gen),
        "noise_dis": blobs(p, t, g, gen),
        "pair_target": pair_target,
        "self_pair": self_pair,
    }
    if cfg.cv_prior is not None:
        # Positions within a few metres, so that the prior's centres fall inside the grid.
        inputs["features"][..., :2] *= 0.05
    ogm_gt = blobs(n, cfg.t_future, g, gen)
    valid = (torch.rand(n, cfg.t_future, generator=gen) > 0.2).float()
    with torch.inference_mode():
        out = model(**inputs)
        loss = losses(out, ogm_gt, valid, cfg)

    tag = name if not overrides else name + "_" + "_".join(f"{k}-{v}" for k, v in overrides.items())
    export(model, OUT / f"network_{tag}.weights.safetensors", {"trained": False, "seed": SEED, "fixture": True})
    tensors = {k: v.contiguous() for k, v in inputs.items()}
    tensors["pair_target"] = tensors["pair_target"].to(torch.int64)
    tensors["self_pair"] = tensors["self_pair"].to(torch.int64)
    tensors["ogm_gt"] = ogm_gt
    tensors["valid"] = valid
    tensors["out.ogm"] = out["ogm"].contiguous()
    if "gdas" in out:
        tensors["out.gdas"] = out["gdas"].contiguous()
        tensors["out.mask"] = out["mask"].contiguous()
    meta = {k: repr(float(v)) for k, v in loss.items()}
    save_file(tensors, str(OUT / f"network_{tag}.case.safetensors"), metadata={"losses": json.dumps(meta)})
    print(tag, {k: float(v) for k, v in loss.items()})


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    make("compact", [3, 1, 4])
    make("compact", [2, 1], use_noise_dis=False)
    make("compact", [2, 1], use_basic_dis=False, use_noise_dis=False)
    make("paper", [3, 1])
    make("compact", [3, 1, 4], cv_prior=0.1)


if __name__ == "__main__":
    main()
