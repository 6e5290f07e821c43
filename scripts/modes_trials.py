"""Ways of placing the best-of-K modes tried on val (docs/modes.md, "The decoder"), in numpy
on the engine's maps, reproducible. Torch-free.

    python3 scripts/modes_trials.py hotel zara1 --stride 10

Per fold and split, one engine pass per window (`Model.forward` for the maps, `Model.predict`
for mode 1, the shipped single prediction), then for every target `K` modes placed by each
rule below, each mode after the first a path that leaves mode 1's in proportion to time and
ends at its endpoint (the engine's fan), except where a rule says otherwise; printed as min
ADE / min FDE over the targets:

- `cells`: the endpoints are the last map's cells by logit, each kept unless within the
  suppression radius of one kept before (mode 1's end first);
- `means`: those cells moved to the weighted means of the map's cells nearest them
  (k-means, mode 1's end fixed);
- `medians`: moved to their weighted geometric medians instead (k-medians, one Weiszfeld
  step an iteration; the engine's rule), also with the softmax sharpened or flattened by a
  temperature (`medians@T`);
- `per-step`: the medians' paths, then every earlier step of every mode placed by the same
  medians on that step's map, started from the fan;
- `cv-mode`: constant velocity's path as mode 2, its end fixed beside mode 1's in the medians.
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
from visionnet_ref.standing import constant_velocity  # noqa: E402
from visionnet_ref.weights_file import windows_of  # noqa: E402

DATA = REPO / "data" / "eth_ucy"
FLOOR = 1e-4  # the engine's SUPPORT_FLOOR
STEPS = 15  # the engine's MEDIAN_STEPS


def cell_centres(config: dict) -> np.ndarray:
    """`[H W, 2]`: every cell's centre in its map's local metres, row-major."""
    g = config["grid"]
    cell = config["extent_m"] / g
    x = -config["anchor"] * config["extent_m"] + (np.arange(g) + 0.5) * cell
    y = -0.5 * config["extent_m"] + (np.arange(g) + 0.5) * cell
    return np.stack(np.meshgrid(x, y, indexing="ij"), -1).reshape(-1, 2)


def softmax(logits: np.ndarray, temperature: float = 1.0) -> np.ndarray:
    z = logits.reshape(-1).astype(np.float64) / temperature
    p = np.exp(z - z.max())
    return p / p.sum()


def suppressed(p: np.ndarray, centres: np.ndarray, first: np.ndarray, k: int, radius: float) -> np.ndarray:
    """`[k, 2]`: `first`, then the cells by probability, each kept unless within `radius` of
    one kept before."""
    kept = [first]
    for i in np.argsort(-p, kind="stable"):
        if len(kept) == k:
            break
        if all(np.hypot(*(centres[i] - q)) >= radius for q in kept):
            kept.append(centres[i])
    return np.array(kept)


def lloyd(p, centres, ends, fixed: int, median: bool, steps: int = STEPS) -> np.ndarray:
    """Weighted k-means (`median=False`) or k-medians of the cells `centres` weighing `p`,
    from `ends`, the first `fixed` ends held; cells below `FLOOR` of the top left out."""
    keep = p >= FLOOR * p.max()
    q, w = centres[keep], p[keep]
    ends = ends.copy()
    for _ in range(steps):
        d2 = ((q[:, None] - ends[None]) ** 2).sum(-1)
        nearest = d2.argmin(1)
        for j in range(fixed, len(ends)):
            mine = nearest == j
            if not mine.any():
                continue
            f = w[mine] / (np.sqrt(d2[mine, j]).clip(1e-3) if median else 1.0)
            ends[j] = (f[:, None] * q[mine]).sum(0) / f.sum()
    return ends


def fan(first: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """`[K, T, 2]`: mode `m` leaves `first` `[T, 2]` in proportion to time, ending at
    `ends[m]` (mode 1 is `first`)."""
    t = len(first)
    f = (np.arange(1, t + 1) / t)[None, :, None]
    paths = first[None] + f * (ends - first[-1])[:, None]
    paths[0] = first
    return paths


def rules(k: int, radius: float, temperatures: list[float]) -> dict:
    """Each rule: `(logits [T, H, W], to_local, to_world, first [T, 2] world, cv [T, 2] world)`
    to `[K, T, 2]` world paths."""

    def make(kind: str, temperature: float = 1.0):
        def rule(logits, centres, to_local, to_world, first, cv):
            p = softmax(logits[-1], temperature)
            start = suppressed(p, centres, to_local(first[-1]), k, radius)
            if kind == "cells":
                return fan(first, to_world(start))
            if kind == "cv-mode":
                start = np.vstack([start[:1], to_local(cv[-1])[None], start[1:-1]])
                paths = fan(first, to_world(lloyd(p, centres, start, 2, True)))
                paths[1] = cv
                return paths
            ends = lloyd(p, centres, start, 1, kind != "means")
            paths = fan(first, to_world(ends))
            if kind == "per-step":
                for s in range(len(first) - 1):
                    step_ends = np.vstack([to_local(first[s])[None], to_local(paths[1:, s])])
                    paths[1:, s] = to_world(lloyd(softmax(logits[s]), centres, step_ends, 1, True))[1:]
            return paths

        return rule

    out = {"cells": make("cells"), "means": make("means"), "medians": make("medians")}
    out |= {f"medians@{t:g}": make("medians", t) for t in temperatures if t != 1.0}
    out |= {"per-step": make("per-step"), "cv-mode": make("cv-mode")}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folds", nargs="+")
    ap.add_argument("--split", default="val")
    ap.add_argument("--stride", type=int, default=10)
    ap.add_argument("--modes", type=int, default=20)
    ap.add_argument("--radius", type=float, default=0.5, help="suppression radius the endpoints start from (m)")
    ap.add_argument("--temperatures", type=float, nargs="*", default=[], help="softmax temperatures beside 1")
    args = ap.parse_args()
    for fold in args.folds:
        model = vp.Model(str(REPO / "weights" / f"visionnet-compact-{fold}.safetensors"), threads=1)
        if model.config.get("future_frame", "target") != "target":
            raise SystemExit(f"{fold}: maps anchored on constant velocity are not handled here")
        centres = cell_centres(model.config)
        table = rules(args.modes, args.radius, args.temperatures)
        errors = {name: [] for name in table}
        for history, future, widths in windows_of(model, fold_files(DATA, fold, args.split), args.stride):
            out = model.forward(history, widths)
            first = model.predict(history, widths)
            cv = constant_velocity(history, future.shape[1])
            for i in range(len(history)):
                c, s = np.cos(out["heading"][i]), np.sin(out["heading"][i])
                rot, origin = np.array([[c, -s], [s, c]]), np.asarray(out["origin"][i])

                def to_local(w, rot=rot, origin=origin):
                    return (w - origin) @ rot

                def to_world(q, rot=rot, origin=origin):
                    return q @ rot.T + origin

                for name, rule in table.items():
                    paths = rule(out["logits"][i], centres, to_local, to_world, first[i], cv[i])
                    e = np.linalg.norm(paths - future[i][None], axis=-1)
                    errors[name].append((e.mean(1).min(), e[:, -1].min()))
        for name, v in errors.items():
            v = np.array(v)
            print(f"{fold} {args.split} K={args.modes} r={args.radius:g} {name:12s} {len(v)} targets  "
                  f"{v[:, 0].mean():.4f} / {v[:, 1].mean():.4f}", flush=True)


if __name__ == "__main__":
    main()
