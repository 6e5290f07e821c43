"""Decoding rules tried on val and not adopted (docs/training.md, Round 12), reproducible.
One engine pass per window, the shipped files' own decoding otherwise. Torch-free.

    python3 scripts/decoding_trials.py scaled-cv eth hotel univ zara1 zara2
    python3 scripts/decoding_trials.py scene-weights eth hotel univ zara1 zara2
    python3 scripts/decoding_trials.py growing-clearance zara1
    python3 scripts/decoding_trials.py smoothed-cv eth hotel univ zara1 zara2
    python3 scripts/decoding_trials.py gated-blend eth hotel univ zara1 zara2
    python3 scripts/decoding_trials.py crowd-radius eth hotel univ zara1 zara2
    python3 scripts/decoding_trials.py by-crowd univ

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
- `gated-blend`: `cv_blend`'s weights chosen on val per step and per group of targets, the
  groups cut by what the engine knows at prediction time: the spread of the step's map (the
  softmax's standard deviation, metres), or the number of neighbours within 2 m at the last
  observed frame (a crowd measure); the map's spread into equal-count bins at val's quantiles.
- `crowd-radius`: the mix by crowd (`cv_blend_crowd`, format_version 9) at several radii and
  numbers of rows, judged without test: each val file of each fold in turn held out, the
  weights chosen on the fold's other val files by either rule, the held-out file's ADE by the
  crowd rows over its ADE by one row for all; and, shown, not used, the test scenes.
- `by-crowd`: no rule; the ADE of the decoded positions mixed by one row of weights (chosen on
  val) over constant velocity's, by the number of others within 2 m at the last observed frame,
  for every target and for the slow walkers (0.1-0.5 m/s), on val and test.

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
from visionnet_ref import cv_blend as cvb  # noqa: E402
from visionnet_ref.cv_blend import GRID, collect, mix  # noqa: E402
from visionnet_ref.splits import fold_files  # noqa: E402
from visionnet_ref.standing import constant_velocity, standing_still  # noqa: E402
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


def gated_blend(folds: list[str]) -> None:
    """`cv_blend` per step and per group: the map's spread (2, 4 or 6 equal-count bins, the
    edges val's quantiles at each step) or the neighbours within 2 m (0, 1, 2 or more)."""
    print("| fold | split | shipped rule | spread, 2 bins | spread, 4 bins | spread, 6 bins | neighbours within 2 m |")
    print("|---|---|---|---|---|---|---|")
    for fold in folds:
        val, test = crowd_inputs(fold, "val"), crowd_inputs(fold, "test")
        steps = val["truth"].shape[1]

        def groups_of(d, rule, edges, steps=steps):
            if rule == "near":
                return np.minimum(near_of(d, 2.0), 2)[:, None].repeat(steps, 1)
            return np.stack([np.searchsorted(edges[t], d["spread"][:, t]) for t in range(steps)], 1)

        rules = [("near", None)] + [("spread", b) for b in (2, 4, 6)]
        chosen = {}
        for rule, bins in rules:
            edges = None if bins is None else [np.quantile(val["spread"][:, t], np.linspace(0, 1, bins + 1)[1:-1])
                                              for t in range(steps)]
            g = groups_of(val, rule, edges)
            weights = np.ones((g.max() + 1, steps))
            for k in range(g.max() + 1):
                for t in range(steps):
                    m = g[:, t] == k
                    if m.any():
                        errs = [np.linalg.norm(mix(val["decoded"][m, t], val["cv"][m, t], w) - val["truth"][m, t],
                                               axis=-1).mean() for w in GRID]
                        weights[k, t] = GRID[int(np.argmin(errs))]
            chosen[(rule, bins)] = (edges, weights)
        shipped, _ = choose_blend(val["decoded"], val["cv"], val["truth"])
        for split, d in (("val", val), ("test", test)):
            cells = [ade_fde(mixed(d["decoded"], d["cv"], shipped), d["truth"])]
            for rule, bins in rules[1:] + rules[:1]:
                edges, weights = chosen[(rule, bins)]
                g = groups_of(d, rule, edges)
                w = weights[np.minimum(g, len(weights) - 1), np.arange(steps)[None]]
                cells.append(ade_fde(mix(d["decoded"], d["cv"], w), d["truth"]))
            print(f"| {fold} | {split} | " + " | ".join(cells) + " |", flush=True)


def crowd_inputs(fold: str, split: str) -> dict:
    """`decoded` (people standing still by constant velocity), `cv`, `truth`, `window` and
    `file` (indices per target), `last` and `second_last` (each target's last two observed
    positions) and `spread` `[N, T]` (the standard deviation in metres of each step's softmax
    over the cells' centres) on every window of `split`, for [`gated_blend`],
    [`crowd_radius`] and [`by_crowd`]."""
    model = vp.Model(weights_file(fold), threads=1)
    speed, dt, cfg = model.config.get("standing_speed"), model.config["dt"], decode_only(model.config)
    cell = model.config["extent_m"] / model.config["grid"]
    parts = {k: [] for k in ("decoded", "cv", "truth", "window", "file", "last", "second_last", "spread")}
    for k, f in enumerate(fold_files(DATA, fold, split)):
        for history, future, out in forward_windows(model, [f], 1):
            pred = vp.decode(out["logits"], out["origin"], out["heading"], config=cfg, advance=out.get("advance"))
            cv = constant_velocity(history, future.shape[1])
            parts["decoded"].append(np.where(standing_still(history, speed, dt)[:, None, None], cv, pred))
            parts["cv"].append(cv)
            parts["truth"].append(future)
            parts["window"].append(np.full(len(history), len(parts["window"])))
            parts["file"].append(np.full(len(history), k))
            parts["last"].append(history[:, -1])
            parts["second_last"].append(history[:, -2])
            logits = np.asarray(out["logits"], dtype=np.float64)
            n, steps, h, w = logits.shape
            z = logits.reshape(n, steps, h * w)
            p = np.exp(z - z.max(-1, keepdims=True))
            p /= p.sum(-1, keepdims=True)
            rows, cols = (g.ravel() * cell for g in np.meshgrid(np.arange(h), np.arange(w), indexing="ij"))
            mr, mc = p @ rows, p @ cols
            parts["spread"].append(np.sqrt(np.maximum(p @ rows**2 - mr**2 + p @ cols**2 - mc**2, 0.0)))
    return {k: np.concatenate(v) for k, v in parts.items()}


def near_of(d: dict, radius: float) -> np.ndarray:
    """Each target's others of its window within `radius` m at the last observed frame."""
    out = np.zeros(len(d["last"]), dtype=np.int64)
    for w in np.unique(d["window"]):
        idx = np.flatnonzero(d["window"] == w)
        out[idx] = cvb.neighbours(d["last"][idx][:, None], radius)
    return out


def crowd_radius(folds: list[str]) -> None:
    """The held-out val files' ADE ratio (crowd rows over one row) at each radius and number
    of rows, and the test scenes' ADE / FDE with each fold's rows chosen on all its val."""
    settings = [(1.0, 2), (1.0, 3), (1.5, 2), (1.5, 3), (2.0, 2), (2.0, 3), (2.0, 4), (3.0, 2)]
    data = {f: (crowd_inputs(f, "val"), crowd_inputs(f, "test")) for f in folds}
    print("| radius | rows | held-out val files: ADE ratio, mean | lower on | "
          + " | ".join(f"{f} test" for f in folds) + " | test average |")
    print("|---|---|---|---|" + "---|" * (len(folds) + 1))
    for radius, rows in settings:
        ratios, tests = [], []
        for f in folds:
            val, test = data[f]
            near = near_of(val, radius)
            for k in np.unique(val["file"]):
                rest, held = val["file"] != k, val["file"] == k
                one, _ = choose_blend(val["decoded"][rest], val["cv"][rest], val["truth"][rest])
                first, crowd, _ = cvb.choose_crowd(val["decoded"][rest], val["cv"][rest], val["truth"][rest],
                                                   near[rest], rows)
                e1 = cvb.scores(val["decoded"][held], val["cv"][held], val["truth"][held], one)[0]
                e2 = cvb.scores_crowd(val["decoded"][held], val["cv"][held], val["truth"][held], near[held],
                                      first, crowd)[0]
                ratios.append(e2 / e1)
            first, crowd, _ = cvb.choose_crowd(val["decoded"], val["cv"], val["truth"], near, rows)
            tests.append(cvb.scores_crowd(test["decoded"], test["cv"], test["truth"], near_of(test, radius),
                                          first, crowd))
        lower = sum(r < 1.0 for r in ratios)
        print(f"| {radius} | {rows} | {np.mean(ratios):.4f} | {lower} of {len(ratios)} | "
              + " | ".join(f"{a:.4f} / {b:.4f}" for a, b in tests)
              + f" | {np.mean([a for a, _ in tests]):.4f} / {np.mean([b for _, b in tests]):.4f} |", flush=True)


def by_crowd(folds: list[str]) -> None:
    """ADE of the one-row mix over constant velocity's, by the others within 2 m."""
    bands = ((0, 1), (1, 2), (2, 4), (4, None))
    print("| fold | split | " + " | ".join(f"{lo}{'+' if hi is None else f'-{hi - 1}' if hi - 1 > lo else ''} near"
                                          for lo, hi in bands) + " | slow walkers, 4+ near |")
    print("|---|---|" + "---|" * (len(bands) + 1))
    for fold in folds:
        val, test = crowd_inputs(fold, "val"), crowd_inputs(fold, "test")
        one, _ = choose_blend(val["decoded"], val["cv"], val["truth"])
        for split, d in (("val", val), ("test", test)):
            near = near_of(d, 2.0)
            mixed_e = np.linalg.norm(mix(d["decoded"], d["cv"], one) - d["truth"], axis=-1).mean(1)
            cv_e = np.linalg.norm(d["cv"] - d["truth"], axis=-1).mean(1)
            speed = np.linalg.norm(d["last"] - d["second_last"], axis=-1) / 0.4
            cells = []
            for lo, hi in bands:
                m = (near >= lo) & (near < (hi or 10**9))
                cells.append(f"{mixed_e[m].mean() / cv_e[m].mean():.3f} ({m.sum()})")
            m = (near >= 4) & (speed >= 0.1) & (speed < 0.5)
            cells.append(f"{mixed_e[m].mean() / cv_e[m].mean():.3f} ({m.sum()})" if m.any() else "")
            print(f"| {fold} | {split} | " + " | ".join(cells) + " |", flush=True)


def fmt(s: dict) -> str:
    return f"{s['ade']:.4f} {s['fde']:.4f} {100 * s['col_pred']:5.2f} {100 * s['col_gt']:5.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("trial", choices=["scaled-cv", "scene-weights", "growing-clearance", "smoothed-cv", "gated-blend",
                                          "crowd-radius", "by-crowd"])
    ap.add_argument("folds", nargs="+")
    args = ap.parse_args()
    trials = {"scaled-cv": scaled_cv, "scene-weights": scene_weights, "growing-clearance": growing_clearance,
              "smoothed-cv": smoothed_cv, "gated-blend": gated_blend,
              "crowd-radius": crowd_radius, "by-crowd": by_crowd}
    trials[args.trial](args.folds)


if __name__ == "__main__":
    main()
