"""Decoding rules tried on val and not adopted (docs/training.md, Round 12), reproducible.
One engine pass per window, the shipped files' own decoding otherwise. Torch-free.

    python3 scripts/decoding_trials.py scaled-cv eth hotel univ zara1 zara2
    python3 scripts/decoding_trials.py scene-weights eth hotel univ zara1 zara2
    python3 scripts/decoding_trials.py growing-clearance zara1
    python3 scripts/decoding_trials.py smoothed-cv eth hotel univ zara1 zara2

- `scaled-cv`: `cv_blend` mixes the decoded positions with constant velocity; here constant
  velocity's displacement at each step is also scaled by a factor chosen on val with the
  step's weight (a damped or sped-up extrapolation).
- `scene-weights`: `cv_blend`'s weights chosen on val with every val file counting equally
  (the mean over files of the error relative to constant velocity's) instead of every
  target; and, with no test, each rule judged on every val file in turn, chosen on the others.
- `growing-clearance`: a clearance that grows with the future step, `c0 + c1 (t - 1)`,
  beside the constant one, with `visionnet_py.keep_apart`'s rule step by step (every target
  giving way, format_version 7's rule).
- `smoothed-cv`: `cv_blend`'s partner extrapolates the mean of the last `k` observed steps
  instead of the last one (`k = 1` is constant velocity), for people standing still too;
  `k` and the weights chosen on val together.

Each prints val (which would decide) and test (which may not) beside the shipped rule.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import visionnet_py as vp

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "training"))
from visionnet_ref import clearance as cl  # noqa: E402
from visionnet_ref.cv_blend import GRID, collect, mix  # noqa: E402
from visionnet_ref.splits import fold_files  # noqa: E402
from visionnet_ref.standing import standing_still  # noqa: E402
from visionnet_ref.weights_file import decode_only, forward_windows  # noqa: E402

DATA = REPO / "data" / "eth_ucy"
SCALES = tuple(round(0.5 + 0.02 * k, 2) for k in range(36))  # 0.50 ... 1.20


def weights_file(fold: str) -> str:
    return str(REPO / "weights" / f"visionnet-compact-{fold}.safetensors")


def ade_fde(pred: np.ndarray, truth: np.ndarray) -> str:
    e = np.linalg.norm(pred - truth, axis=-1)
    return f"{e.mean():.4f} / {e[:, -1].mean():.4f}"


def scaled(cv, scales):
    """Constant velocity `[N, T, 2]` with its displacement at step `t` scaled by `scales[t]`
    (`x + s_t (cv_t - x)`, `x` the last observed position)."""
    step = cv[:, 1] - cv[:, 0]
    last = (cv[:, 0] - step)[:, None]
    return last + np.asarray(scales, dtype=np.float64)[None, :, None] * (cv - last)


def mixed(decoded, cv, weights, scales=None):
    """`cv_blend`'s mix (`visionnet_ref.cv_blend.mix`) with constant velocity scaled by `scales`."""
    return mix(decoded, cv if scales is None else scaled(cv, scales), weights)


def choose_blend(decoded, cv, truth, scales=(1.0,), groups=None):
    """Per step, the (weight, scale) with the lowest mean error; with `groups` (a file index
    per target), the lowest mean over files of the error relative to constant velocity's."""
    steps = decoded.shape[1]
    candidates = {s: scaled(cv, [s] * steps) for s in scales}
    chosen_w, chosen_s = [], []
    for t in range(steps):
        ref = np.linalg.norm(cv[:, t] - truth[:, t], axis=-1)
        best = None
        for s, c in candidates.items():
            for w in GRID:
                e = np.linalg.norm(mix(decoded[:, t], c[:, t], w) - truth[:, t], axis=-1)
                if groups is None:
                    obj = e.mean()
                else:
                    obj = np.mean([e[groups == g].mean() / ref[groups == g].mean() for g in np.unique(groups)])
                if best is None or obj < best[0] - 1e-12:
                    best = (obj, w, s)
        chosen_w.append(best[1])
        chosen_s.append(best[2])
    return np.array(chosen_w), np.array(chosen_s)


def scaled_cv(folds: list[str]) -> None:
    print("| fold | val, shipped rule | val, with scales | test, shipped rule | test, with scales | scales chosen |")
    print("|---|---|---|---|---|---|")
    for fold in folds:
        w = weights_file(fold)
        val = collect(w, fold_files(DATA, fold, "val"), 1, None)
        test = collect(w, fold_files(DATA, fold, "test"), 1, None)
        w0, _ = choose_blend(*val)
        w1, s1 = choose_blend(*val, scales=SCALES)
        print(f"| {fold} | {ade_fde(mixed(val[0], val[1], w0), val[2])} | "
              f"{ade_fde(mixed(val[0], val[1], w1, s1), val[2])} | {ade_fde(mixed(test[0], test[1], w0), test[2])} | "
              f"{ade_fde(mixed(test[0], test[1], w1, s1), test[2])} | {' '.join(f'{s:.2f}' for s in s1)} |", flush=True)


def scene_weights(folds: list[str]) -> None:
    print("| fold | test, every target counts (shipped) | test, every val file counts | "
          "held-out val file / CV, every target | every val file |")
    print("|---|---|---|---|---|")
    all_ratios = {"pooled": [], "balanced": []}
    for fold in folds:
        w = weights_file(fold)
        parts = [collect(w, [f], 1, None) for f in fold_files(DATA, fold, "val")]
        decoded, cv, truth = (np.concatenate([p[k] for p in parts]) for k in range(3))
        groups = np.concatenate([np.full(len(p[0]), g) for g, p in enumerate(parts)])
        test = collect(w, fold_files(DATA, fold, "test"), 1, None)
        pooled, _ = choose_blend(decoded, cv, truth)
        balanced, _ = choose_blend(decoded, cv, truth, groups=groups)
        ratios = {"pooled": [], "balanced": []}
        for g in range(len(parts)):
            rest, held = groups != g, groups == g
            ref = np.linalg.norm(cv[held] - truth[held], axis=-1).mean()
            for rule in ratios:
                wg, _ = choose_blend(decoded[rest], cv[rest], truth[rest],
                                     groups=groups[rest] if rule == "balanced" else None)
                e = np.linalg.norm(mixed(decoded[held], cv[held], wg) - truth[held], axis=-1).mean()
                ratios[rule].append(e / ref)
        for rule in ratios:
            all_ratios[rule] += ratios[rule]
        print(f"| {fold} | {ade_fde(mixed(test[0], test[1], pooled), test[2])} | "
              f"{ade_fde(mixed(test[0], test[1], balanced), test[2])} | "
              f"{np.mean(ratios['pooled']):.4f} | {np.mean(ratios['balanced']):.4f} |", flush=True)
    print(f"\nheld-out val files, mean error / constant velocity's over {len(all_ratios['pooled'])} files: "
          f"every target {np.mean(all_ratios['pooled']):.4f}, every val file {np.mean(all_ratios['balanced']):.4f}")


def keep_apart_by_step(pred: np.ndarray, clearances: list[float]) -> np.ndarray:
    """The rule of `crates/visionnet-core/src/separation.rs` (`visionnet_py.keep_apart`) with
    a clearance per step: step by step, pairs swept (at most 10 times) and pushed apart, each
    by half the shortfall at the step, or by the whole shortfall half-way from the step before."""
    out = np.array(pred, dtype=np.float64)
    n = len(out)
    for t, c in enumerate(clearances):
        for _ in range(10):
            moved = False
            for i in range(n):
                for j in range(i + 1, n):
                    gap = out[j, t] - out[i, t]
                    push = None
                    d = np.hypot(*gap)
                    if d > 0 and c - d > 1e-9:
                        push = (gap, 0.5 * (c - d))
                    elif t > 0:
                        half = 0.5 * (gap + out[j, t - 1] - out[i, t - 1])
                        dh = np.hypot(*half)
                        if dh > 0 and c - dh > 1e-9:
                            push = (half, c - dh)
                    if push is not None:
                        u = push[1] * push[0] / np.hypot(*push[0])
                        out[i, t] -= u
                        out[j, t] += u
                        moved = True
            if not moved:
                break
    return out


def growing_clearance(folds: list[str]) -> None:
    settings = [(0.4, 0.0), (0.5, 0.0), (0.6, 0.0), (0.3, 0.02), (0.35, 0.02), (0.3, 0.03), (0.25, 0.04), (0.3, 0.04),
                (0.25, 0.05), (0.2, 0.06)]
    for fold in folds:
        w = weights_file(fold)
        for split in ("val", "test"):
            windows = cl.collect(w, fold_files(DATA, fold, split), 1, None)
            crowd = next(p for p, _, _ in windows if len(p) > 3)
            if not np.allclose(keep_apart_by_step(crowd, [0.4] * crowd.shape[1]), vp.keep_apart(crowd, 0.4), atol=1e-9):
                raise SystemExit("keep_apart_by_step differs from visionnet_py.keep_apart at a constant clearance")
            print(f"\n{fold} {split}: c0 c1 ADE FDE Col-I% Col-II%")
            print(f"  none        {fmt(cl.scores(windows, None))}")
            for c0, c1 in settings:
                steps = windows[0][0].shape[1]
                cs = [c0 + c1 * t for t in range(steps)]
                kept = [(keep_apart_by_step(p, cs) if len(p) > 1 else p, g, s) for p, g, s in windows]
                print(f"  {c0:.2f} {c1:.2f}   {fmt(cl.scores(kept, None))}", flush=True)


def smoothed(history: np.ndarray, k: int, steps: int) -> np.ndarray:
    """`[N, steps, 2]`: the last observed position moved on by the mean of the last `k`
    observed steps at every future step (`k = 1`: constant velocity)."""
    step = (history[:, -1] - history[:, -1 - k]) / k
    return history[:, -1:] + np.arange(1, steps + 1, dtype=np.float64)[None, :, None] * step[:, None]


def smoothed_cv(folds: list[str]) -> None:
    steps = None
    for fold in folds:
        model = vp.Model(weights_file(fold), threads=1)
        speed, dt, cfg = model.config.get("standing_speed"), model.config["dt"], decode_only(model.config)
        parts = {}
        for split in ("val", "test"):
            maps, hist, truth = [], [], []
            for history, future, out in forward_windows(model, fold_files(DATA, fold, split), 1):
                maps.append(vp.decode(out["logits"], out["origin"], out["heading"], config=cfg,
                                      advance=out.get("advance")))
                hist.append(history)
                truth.append(future)
            parts[split] = tuple(np.concatenate(x) for x in (maps, hist, truth))

        def inputs(split, k, parts=parts, speed=speed, dt=dt):
            """`(decoded, partner, truth)` of `split`: people standing still by the partner."""
            decoded, history, truth = parts[split]
            partner = smoothed(history, k, truth.shape[1])
            still = standing_still(history, speed, dt)[:, None, None]
            return np.where(still, partner, decoded), partner, truth

        if steps is None:
            steps = range(1, parts["val"][1].shape[1])  # k = 1 ... T_obs - 1
            print("| fold | split | " + " | ".join(f"k = {k}" for k in steps) + " | k val chooses |")
            print("|---|---|" + "---|" * (len(steps) + 1))
        rows = {"val": [], "test": []}
        for k in steps:
            w, _ = choose_blend(*inputs("val", k))  # the weights chosen on val for this k
            for split in rows:
                d, c, t = inputs(split, k)
                rows[split].append(ade_fde(mixed(d, c, w), t))
        chosen = steps[int(np.argmin([float(r.split(" / ")[0]) for r in rows["val"]]))]
        for split, row in rows.items():
            print(f"| {fold} | {split} | " + " | ".join(row) + f" | {chosen if split == 'val' else ''} |", flush=True)


def fmt(s: dict) -> str:
    return f"{s['ade']:.4f} {s['fde']:.4f} {100 * s['col_pred']:5.2f} {100 * s['col_gt']:5.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("trial", choices=["scaled-cv", "scene-weights", "growing-clearance", "smoothed-cv"])
    ap.add_argument("folds", nargs="+")
    args = ap.parse_args()
    trials = {"scaled-cv": scaled_cv, "scene-weights": scene_weights, "growing-clearance": growing_clearance,
              "smoothed-cv": smoothed_cv}
    trials[args.trial](args.folds)


if __name__ == "__main__":
    main()
