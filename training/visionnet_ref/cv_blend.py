"""Chooses a trained model's `cv_blend` (config key of format_version 6) on its val files.

Future step `t` of every target is predicted as `w_t p_t + (1 - w_t) c_t`: `p_t` the position
decoded from its maps (constant velocity for a target standing still under the file's
`standing_speed`) and `c_t` constant velocity's (`crates/visionnet-core/src/cv_blend.rs`,
docs/DESIGN.md "Mixing with constant velocity"). Like `standing_speed`, it is a decoding
setting, not a weight. This tool runs the engine once per val window (`visionnet_py.Model.forward`,
the maps decoded by `visionnet_py.decode` with the file's own decoding), and for each step on its
own (the ADE is a mean over steps, so each step's weight can be chosen alone) takes the weight on
a grid of 0.05 with the lowest mean error; ties go to the larger weight. The weights go into the
file's `config` with the scores under `training.cv_blend`; where every step chose 1, nothing is
written. The network's weights are untouched. Torch-free.

With `--crowd-radius R --crowd-rows K` (config keys `cv_blend_crowd` and `cv_blend_radius`,
format_version 9) the weights are chosen the same way for each crowd apart: `cv_blend` on the
targets with no other target of their window within `R` metres at the last observed frame, and
row `k - 1` of `cv_blend_crowd` on those with `k` (the last row: `K` or more).

    python3 -m visionnet_ref.cv_blend weights/visionnet-compact-zara1.safetensors --fold zara1
    python3 -m visionnet_ref.cv_blend weights/visionnet-compact-zara1.safetensors --fold zara1 \
        --crowd-radius 1.5 --crowd-rows 3
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import visionnet_py as vp

from .splits import fold_files
from .standing import constant_velocity, with_standing
from .weights_file import decode_only, forward_windows, recorded_val_stride, selector_parser, set_decoding

REPO = Path(__file__).resolve().parents[2]
# The config key `cv_blend` came with format_version 6, `cv_blend_crowd` with 9.
BLEND_FORMAT_VERSION = 6
CROWD_FORMAT_VERSION = 9
# The weights tried at each step, largest first (ties go to the decoded positions).
GRID = tuple(round(1.0 - 0.05 * k, 2) for k in range(21))


def mix(decoded: np.ndarray, cv: np.ndarray, weights) -> np.ndarray:
    """`w_t decoded_t + (1 - w_t) cv_t` for `[N, T, 2]` positions, `weights` one per step, one
    per target and step (`[N, T]`, as [`crowd_weights`] gives) or one for every step (`None`:
    `decoded` itself)."""
    if weights is None:
        return decoded
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim == 1:
        w = w[None, :, None]
    elif w.ndim == 2:
        w = w[..., None]
    return w * decoded + (1.0 - w) * cv


def neighbours(history: np.ndarray, radius: float) -> np.ndarray:
    """`[N]`: for each of one window's (or scene's) targets, how many of the others stand
    strictly within `radius` metres of it at the last observed frame (the engine's
    `cv_blend::neighbours_within`)."""
    last = np.asarray(history, dtype=np.float64)[:, -1]
    gaps = np.hypot(*(last[:, None] - last[None]).transpose(2, 0, 1))
    return (gaps < radius).sum(1) - 1


def crowd_weights(weights, crowd, near: np.ndarray) -> np.ndarray:
    """`[N, T]`: each target's weights, `weights` for one with no one near and row
    `min(k, len(crowd)) - 1` of `crowd` for one with `k` others near."""
    rows = np.asarray([weights] + [list(r) for r in crowd], dtype=np.float64)
    return rows[np.minimum(near, len(crowd))]


def blend(decoded: np.ndarray, history: np.ndarray, weights, crowd=None, radius: float | None = None) -> np.ndarray:
    """`decoded` `[N, T, 2]` mixed with the constant velocity of `history` `[N, T_obs, 2]` (one
    window's or scene's targets): step `t` is `w_t decoded_t + (1 - w_t) cv_t` (the engine's
    rule; `None`: `decoded` itself), the weights of each target's crowd where `crowd` (the
    file's `cv_blend_crowd`, with `radius` its `cv_blend_radius`) is given."""
    if weights is not None and np.shape(weights) != (decoded.shape[1],):
        raise ValueError(f"cv_blend has {np.size(weights)} weights, the predictions {decoded.shape[1]} steps")
    cv = constant_velocity(history, decoded.shape[1])
    if weights is None or not crowd:
        return mix(decoded, cv, weights)
    if radius is None:
        raise ValueError("cv_blend_crowd needs cv_blend_radius")
    return mix(decoded, cv, crowd_weights(weights, crowd, neighbours(history, radius)))


def collect(
    weights: str | Path, files: list[Path], stride: int, threads: int | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`(decoded, cv, truth)`, each `[targets, T, 2]`, on the windows of `files` at `stride`:
    the positions as the file decodes them without its `cv_blend` (standing targets by constant
    velocity under its `standing_speed`), constant velocity's, and the true future."""
    return collect_near(weights, files, stride, threads, None)[:3]


def collect_near(
    weights: str | Path, files: list[Path], stride: int, threads: int | None, radius: float | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """[`collect`]'s arrays and `near` `[targets]`, each target's others of its window within
    `radius` metres at the last observed frame ([`neighbours`]; zeros without a radius)."""
    model = vp.Model(str(weights), threads=threads)
    standing, dt = model.config.get("standing_speed"), model.config["dt"]
    cfg = decode_only(model.config)
    decoded, cv, truth, near = [], [], [], []
    for history, future, out in forward_windows(model, files, stride):
        pred = vp.decode(out["logits"], out["origin"], out["heading"], config=cfg, advance=out.get("advance"))
        decoded.append(with_standing(pred, history, standing, dt))
        cv.append(constant_velocity(history, future.shape[1]))
        truth.append(future)
        near.append(np.zeros(len(history), dtype=np.int64) if radius is None else neighbours(history, radius))
    if not decoded:
        raise ValueError(f"no windows in {[str(f) for f in files]} at stride {stride}")
    return np.concatenate(decoded), np.concatenate(cv), np.concatenate(truth), np.concatenate(near)


def choose(decoded: np.ndarray, cv: np.ndarray, truth: np.ndarray) -> tuple[list[float], np.ndarray]:
    """The weight of each step with the lowest mean error (ties to the larger), and the mean
    error `[len(GRID), T]` of every weight at every step."""
    errors = np.stack([
        np.linalg.norm(mix(decoded, cv, w) - truth, axis=-1).mean(axis=0) for w in GRID
    ])
    best = errors.argmin(axis=0)  # the first minimum: the largest weight among ties
    return [GRID[k] for k in best], errors


def choose_crowd(
    decoded: np.ndarray, cv: np.ndarray, truth: np.ndarray, near: np.ndarray, rows: int
) -> tuple[list[float], list[list[float]], list[int]]:
    """[`choose`] for each crowd apart: `(weights, crowd, counts)`, `weights` on the targets
    with no one near, row `k - 1` of `crowd` on those with `k` (`rows` rows, the last for
    `rows` or more), and how many targets chose each; a crowd without targets takes the
    weights of the one before it."""
    group = np.minimum(near, rows)
    chosen, counts = [], []
    for k in range(rows + 1):
        m = group == k
        counts.append(int(m.sum()))
        if m.any():
            chosen.append(choose(decoded[m], cv[m], truth[m])[0])
        else:
            chosen.append(list(chosen[-1]) if chosen else [1.0] * decoded.shape[1])
    return chosen[0], chosen[1:], counts


def scores_crowd(decoded, cv, truth, near, weights, crowd) -> tuple[float, float]:
    """(ADE, FDE) of `decoded` mixed by each target's crowd's weights ([`crowd_weights`])."""
    return scores(decoded, cv, truth, crowd_weights(weights, crowd, near))


def scores(decoded: np.ndarray, cv: np.ndarray, truth: np.ndarray, weights) -> tuple[float, float]:
    """(ADE, FDE) of `decoded` mixed with `cv` by `weights` (`None`: unmixed)."""
    e = np.linalg.norm(mix(decoded, cv, weights) - truth, axis=-1)
    return float(e.mean()), float(e[:, -1].mean())


def set_cv_blend(
    path: str | Path, weights, record: dict, val: tuple[float, float] | None = None,
    crowd=None, radius: float | None = None,
) -> None:
    """Writes `weights` into the file's config (removing the key for `None`), with `crowd` and
    `radius` as its `cv_blend_crowd` and `cv_blend_radius` (removed where `crowd` is `None`),
    and `record` under `training.cv_blend`, atomically. Setting weights lifts the file to
    format_version 6, the version that has the key, and crowd rows to 9. `val` replaces the
    training metadata's `val_ade`/`val_fde`."""
    rows = [] if weights is None else [("cv_blend", weights)]
    if crowd is not None:
        if weights is None:
            raise ValueError("cv_blend_crowd: only with cv_blend")
        if not crowd:
            raise ValueError("cv_blend_crowd: at least one row of weights")
        if radius is None or not (np.isfinite(radius) and radius > 0):
            raise ValueError(f"cv_blend_radius = {radius} must be a positive distance in metres")
        rows += [(f"cv_blend_crowd[{k}]", r) for k, r in enumerate(crowd)]
    for name, row in rows:
        bad = [(t, w) for t, w in enumerate(row) if not (0.0 <= float(w) <= 1.0)]
        if bad:
            raise ValueError(f"{name}[{bad[0][0]}] = {bad[0][1]} must lie in [0, 1]")

    def edit(config: dict) -> int | None:
        config.pop("cv_blend_crowd", None)
        config.pop("cv_blend_radius", None)
        if weights is None:
            config.pop("cv_blend", None)
            return None
        t_future = config["t_pred"] - config["t_obs"]
        for name, row in rows:
            if len(row) != t_future:
                raise ValueError(f"{name} has {len(row)} weights, the model predicts {t_future} steps")
        config["cv_blend"] = [float(w) for w in weights]
        if crowd is None:
            return BLEND_FORMAT_VERSION
        config["cv_blend_crowd"] = [[float(w) for w in r] for r in crowd]
        config["cv_blend_radius"] = float(radius)
        return CROWD_FORMAT_VERSION

    set_decoding(path, edit, "cv_blend", record, val)


def main(argv=None) -> int:
    ap = selector_parser(__doc__, REPO / "data" / "eth_ucy")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--crowd-radius", type=float, default=None, metavar="R",
                    help="choose the weights per crowd: by the others within R metres (cv_blend_crowd)")
    ap.add_argument("--crowd-rows", type=int, default=3, metavar="K",
                    help="with --crowd-radius, rows for 1 ... K or more others near (default 3)")
    ap.add_argument("--dry-run", action="store_true", help="print the scores, change nothing")
    args = ap.parse_args(argv)
    if args.split == "test":
        ap.error("cv_blend is chosen on val or train, never on test")
    if args.crowd_radius is not None and not (args.crowd_radius > 0 and args.crowd_rows >= 1):
        ap.error("--crowd-radius must be positive and --crowd-rows at least 1")
    files = fold_files(args.data, args.fold, args.split)
    decoded, cv, truth, near = collect_near(args.weights, files, args.stride, args.threads, args.crowd_radius)
    weights, errors = choose(decoded, cv, truth)
    plain, mixed = scores(decoded, cv, truth, None), scores(decoded, cv, truth, weights)
    alone = scores(cv, cv, truth, None)
    print(f"{args.split} at stride {args.stride}, {decoded.shape[0]} targets")
    print(f"  decoded           ADE {plain[0]:.4f} FDE {plain[1]:.4f}")
    print(f"  constant velocity ADE {alone[0]:.4f} FDE {alone[1]:.4f}")
    print(f"  mixed             ADE {mixed[0]:.4f} FDE {mixed[1]:.4f}")
    print("  weights by step   " + " ".join(f"{w:.2f}" for w in weights))
    chosen, crowd = (None if all(w == 1.0 for w in weights) else weights), None
    crowd_record = None
    if args.crowd_radius is not None:
        first, rows, counts = choose_crowd(decoded, cv, truth, near, args.crowd_rows)
        by_crowd = scores_crowd(decoded, cv, truth, near, first, rows)
        print(f"  by crowd (others within {args.crowd_radius} m: 0 ... {args.crowd_rows}+, "
              f"{' / '.join(map(str, counts))} targets) ADE {by_crowd[0]:.4f} FDE {by_crowd[1]:.4f}")
        for k, row in enumerate([first] + rows):
            print(f"    {k}{'+' if k == args.crowd_rows else ' '} " + " ".join(f"{w:.2f}" for w in row))
        chosen, crowd = first, rows
        crowd_record = {"radius": args.crowd_radius, "rows": args.crowd_rows, "targets": counts,
                        "ade": round(by_crowd[0], 5), "fde": round(by_crowd[1], 5)}
    if not args.dry_run:
        record = {
            "chosen": chosen,
            "selected_on": args.split,
            "stride": args.stride,
            "files": [f.name for f in files],
            "grid": 0.05,
            "ade": {"decoded": round(plain[0], 5), "constant_velocity": round(alone[0], 5),
                    "mixed": round(mixed[0], 5)},
            "fde": {"decoded": round(plain[1], 5), "constant_velocity": round(alone[1], 5),
                    "mixed": round(mixed[1], 5)},
            "step_error": {
                "decoded": [round(float(x), 5) for x in errors[0]],
                "constant_velocity": [round(float(x), 5) for x in errors[-1]],
                "mixed": [round(float(errors[GRID.index(w), t]), 5) for t, w in enumerate(weights)],
            },
        }
        if crowd_record is not None:
            record["crowd"] = crowd_record
        # The val scores training recorded, re-taken as the file now decodes, on the windows
        # training validated on.
        val = None
        stride = recorded_val_stride(args.weights, args.split)
        if stride is not None:
            d, c, t, n = collect_near(args.weights, files, stride, args.threads, args.crowd_radius)
            val = scores(d, c, t, chosen) if crowd is None else scores_crowd(d, c, t, n, chosen, crowd)
            record["val_stride_scores"] = {"stride": stride, "ade": round(val[0], 5), "fde": round(val[1], 5)}
        set_cv_blend(args.weights, chosen, record, val, crowd=crowd, radius=args.crowd_radius if crowd else None)
        print(f"wrote cv_blend = {chosen}" + (f", cv_blend_crowd = {crowd}" if crowd else "") + f" to {args.weights}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
