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

    python3 -m visionnet_ref.cv_blend weights/visionnet-compact-zara1.safetensors --fold zara1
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
# The config key `cv_blend` came with format_version 6.
BLEND_FORMAT_VERSION = 6
# The weights tried at each step, largest first (ties go to the decoded positions).
GRID = tuple(round(1.0 - 0.05 * k, 2) for k in range(21))


def mix(decoded: np.ndarray, cv: np.ndarray, weights) -> np.ndarray:
    """`w_t decoded_t + (1 - w_t) cv_t` for `[N, T, 2]` positions, `weights` one per step or one
    for every step (`None`: `decoded` itself)."""
    if weights is None:
        return decoded
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim:
        w = w[None, :, None]
    return w * decoded + (1.0 - w) * cv


def blend(decoded: np.ndarray, history: np.ndarray, weights) -> np.ndarray:
    """`decoded` `[N, T, 2]` mixed with the constant velocity of `history` `[N, T_obs, 2]`: step
    `t` is `w_t decoded_t + (1 - w_t) cv_t` (the engine's rule; `None`: `decoded` itself)."""
    if weights is not None and np.shape(weights) != (decoded.shape[1],):
        raise ValueError(f"cv_blend has {np.size(weights)} weights, the predictions {decoded.shape[1]} steps")
    return mix(decoded, constant_velocity(history, decoded.shape[1]), weights)


def collect(
    weights: str | Path, files: list[Path], stride: int, threads: int | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`(decoded, cv, truth)`, each `[targets, T, 2]`, on the windows of `files` at `stride`:
    the positions as the file decodes them without its `cv_blend` (standing targets by constant
    velocity under its `standing_speed`), constant velocity's, and the true future."""
    model = vp.Model(str(weights), threads=threads)
    standing, dt = model.config.get("standing_speed"), model.config["dt"]
    cfg = decode_only(model.config)
    decoded, cv, truth = [], [], []
    for history, future, out in forward_windows(model, files, stride):
        pred = vp.decode(out["logits"], out["origin"], out["heading"], config=cfg, advance=out.get("advance"))
        decoded.append(with_standing(pred, history, standing, dt))
        cv.append(constant_velocity(history, future.shape[1]))
        truth.append(future)
    if not decoded:
        raise ValueError(f"no windows in {[str(f) for f in files]} at stride {stride}")
    return np.concatenate(decoded), np.concatenate(cv), np.concatenate(truth)


def choose(decoded: np.ndarray, cv: np.ndarray, truth: np.ndarray) -> tuple[list[float], np.ndarray]:
    """The weight of each step with the lowest mean error (ties to the larger), and the mean
    error `[len(GRID), T]` of every weight at every step."""
    errors = np.stack([
        np.linalg.norm(mix(decoded, cv, w) - truth, axis=-1).mean(axis=0) for w in GRID
    ])
    best = errors.argmin(axis=0)  # the first minimum: the largest weight among ties
    return [GRID[k] for k in best], errors


def scores(decoded: np.ndarray, cv: np.ndarray, truth: np.ndarray, weights) -> tuple[float, float]:
    """(ADE, FDE) of `decoded` mixed with `cv` by `weights` (`None`: unmixed)."""
    e = np.linalg.norm(mix(decoded, cv, weights) - truth, axis=-1)
    return float(e.mean()), float(e[:, -1].mean())


def set_cv_blend(
    path: str | Path, weights, record: dict, val: tuple[float, float] | None = None
) -> None:
    """Writes `weights` into the file's config (removing the key for `None`) and `record` under
    `training.cv_blend`, atomically. Setting weights lifts the file to format_version 6, the
    version that has the key. `val` replaces the training metadata's `val_ade`/`val_fde`."""
    if weights is not None:
        weights = [float(w) for w in weights]
        bad = [(t, w) for t, w in enumerate(weights) if not (0.0 <= w <= 1.0)]
        if bad:
            raise ValueError(f"cv_blend[{bad[0][0]}] = {bad[0][1]} must lie in [0, 1]")

    def edit(config: dict) -> int | None:
        if weights is None:
            config.pop("cv_blend", None)
            return None
        t_future = config["t_pred"] - config["t_obs"]
        if len(weights) != t_future:
            raise ValueError(f"cv_blend has {len(weights)} weights, the model predicts {t_future} steps")
        config["cv_blend"] = weights
        return BLEND_FORMAT_VERSION

    set_decoding(path, edit, "cv_blend", record, val)


def main(argv=None) -> int:
    ap = selector_parser(__doc__, REPO / "data" / "eth_ucy")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--dry-run", action="store_true", help="print the scores, change nothing")
    args = ap.parse_args(argv)
    if args.split == "test":
        ap.error("cv_blend is chosen on val or train, never on test")
    files = fold_files(args.data, args.fold, args.split)
    decoded, cv, truth = collect(args.weights, files, args.stride, args.threads)
    weights, errors = choose(decoded, cv, truth)
    plain, mixed = scores(decoded, cv, truth, None), scores(decoded, cv, truth, weights)
    alone = scores(cv, cv, truth, None)
    print(f"{args.split} at stride {args.stride}, {decoded.shape[0]} targets")
    print(f"  decoded           ADE {plain[0]:.4f} FDE {plain[1]:.4f}")
    print(f"  constant velocity ADE {alone[0]:.4f} FDE {alone[1]:.4f}")
    print(f"  mixed             ADE {mixed[0]:.4f} FDE {mixed[1]:.4f}")
    print("  weights by step   " + " ".join(f"{w:.2f}" for w in weights))
    chosen = None if all(w == 1.0 for w in weights) else weights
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
        # The val scores training recorded, re-taken as the file now decodes, on the windows
        # training validated on.
        val = None
        stride = recorded_val_stride(args.weights, args.split)
        if stride is not None:
            val = scores(*collect(args.weights, files, stride, args.threads), chosen)
            record["val_stride_scores"] = {"stride": stride, "ade": round(val[0], 5), "fde": round(val[1], 5)}
        set_cv_blend(args.weights, chosen, record, val)
        print(f"wrote cv_blend = {chosen} to {args.weights}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
