"""Chooses a trained model's `standing_speed` (config key of format_version 5) on its val files.

Targets whose last observed speed is below `standing_speed` m/s are predicted by constant
velocity instead of being decoded from their maps (`crates/visionnet-core/src/standing.rs`,
docs/DESIGN.md "People standing still"). Like `decode_window`, it is a decoding setting, not a
weight. This tool runs the engine once per val window (`visionnet_py.Model.forward`, the
maps decoded by `visionnet_py.decode` with the file's own decoding), replaces the standing
targets' positions by constant velocity at every candidate speed, and writes the speed with the
lowest val ADE into the file's `config`, with the scores under `training.standing_speed`.
"none" is a candidate as well: where it wins, nothing is written. The weights are untouched.
Torch-free.

    python3 -m visionnet_ref.standing weights/visionnet-compact-zara1.safetensors --fold zara1 --stride 10
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import visionnet_py as vp

from .splits import fold_files
from .weights_file import decode_only, forward_windows, scores_follow_decoding, selector_parser, set_decoding

REPO = Path(__file__).resolve().parents[2]
CANDIDATES = (0.05, 0.1, 0.15, 0.2, 0.3)
# The config key `standing_speed` came with format_version 5.
STANDING_FORMAT_VERSION = 5


def constant_velocity(history: np.ndarray, t_future: int) -> np.ndarray:
    """`[N, t_future, 2]`: the last observed step of each `[N, T_obs, 2]` history repeated."""
    step = history[:, -1] - history[:, -2]
    k = np.arange(1, t_future + 1, dtype=np.float64)[None, :, None]
    return history[:, -1:, :] + k * step[:, None, :]


def standing_still(history: np.ndarray, speed: float | None, dt: float) -> np.ndarray:
    """`[N]` booleans: the targets of `history` `[N, T_obs, 2]` whose last step is shorter than
    `speed * dt` metres (the engine's `standing::is_standing`; `None`: none of them)."""
    if speed is None:
        return np.zeros(len(history), dtype=bool)
    return np.linalg.norm(history[:, -1] - history[:, -2], axis=-1) < speed * dt


def with_standing(decoded: np.ndarray, history: np.ndarray, speed: float | None, dt: float) -> np.ndarray:
    """`decoded` with the targets whose last step is shorter than `speed * dt` metres replaced by
    constant velocity (the engine's rule; `None`: `decoded` itself)."""
    if speed is None:
        return decoded
    still = standing_still(history, speed, dt)
    return np.where(still[:, None, None], constant_velocity(history, decoded.shape[1]), decoded)


def score_speeds(
    weights: str | Path,
    files: list[Path],
    candidates: tuple[float | None, ...],
    stride: int,
    threads: int | None,
) -> dict[float | None, tuple[float, float, int, int]]:
    """`{speed: (ADE, FDE, targets, standing targets)}` on the windows of `files` at `stride`."""
    from .cv_blend import blend

    model = vp.Model(str(weights), threads=threads)
    mix, dt = model.config.get("cv_blend"), model.config["dt"]
    crowd, radius = model.config.get("cv_blend_crowd"), model.config.get("cv_blend_radius")
    cfg = decode_only(model.config)
    errors: dict[float | None, list[np.ndarray]] = {s: [] for s in candidates}
    standing: dict[float | None, int] = dict.fromkeys(candidates, 0)
    for history, future, out in forward_windows(model, files, stride):
        decoded = vp.decode(out["logits"], out["origin"], out["heading"], config=cfg, advance=out.get("advance"))
        for s in candidates:
            # As the file would decode, its `cv_blend` (if any) after the standing targets.
            pred = blend(with_standing(decoded, history, s, dt), history, mix, crowd, radius)
            errors[s].append(np.linalg.norm(pred - future, axis=-1))
            standing[s] += int(standing_still(history, s, dt).sum())
    scores = {}
    for s, parts in errors.items():
        if not parts:
            raise ValueError(f"no windows in {[str(f) for f in files]} at stride {stride}")
        e = np.concatenate(parts)
        scores[s] = (float(e.mean()), float(e[:, -1].mean()), int(e.shape[0]), standing[s])
    return scores


def set_standing_speed(
    path: str | Path, speed: float | None, record: dict, val: tuple[float, float] | None = None
) -> None:
    """Writes `speed` into the file's config (removing the key for `None`) and `record` under
    `training.standing_speed`, atomically. Setting a speed lifts the file to format_version 5,
    the version that has the key. `val` replaces the training metadata's `val_ade`/`val_fde`."""
    if speed is not None and not (np.isfinite(speed) and speed > 0):
        raise ValueError(f"standing_speed = {speed} must be a positive speed in m/s")

    def edit(config: dict) -> int | None:
        if speed is None:
            # With no one standing still there is no one for the clearance to hold.
            config.pop("standing_speed", None)
            config.pop("clearance_holds_standing", None)
            return None
        config["standing_speed"] = speed
        return STANDING_FORMAT_VERSION

    set_decoding(path, edit, "standing_speed", record, val)


def parse_candidates(text: str) -> tuple[float | None, ...]:
    """`"none,0.1,0.2"` -> `(None, 0.1, 0.2)`; "none" is always among them."""
    out: list[float | None] = [None]
    for part in text.split(","):
        part = part.strip()
        if part == "none":
            continue
        v = float(part)
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{part}: a candidate speed must be positive")
        out.append(v)
    return tuple(out)


def main(argv=None) -> int:
    ap = selector_parser(__doc__, REPO / "data" / "eth_ucy")
    ap.add_argument(
        "--candidates",
        default=",".join(map(str, CANDIDATES)),
        help="speeds to try in m/s, comma-separated (none, no replacement, is always tried)",
    )
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--dry-run", action="store_true", help="print the scores, change nothing")
    args = ap.parse_args(argv)
    if args.split == "test":
        ap.error("standing_speed is chosen on val or train, never on test")
    try:
        candidates = parse_candidates(args.candidates)
    except ValueError as e:
        ap.error(f"--candidates: {e}")
    files = fold_files(args.data, args.fold, args.split)
    scores = score_speeds(args.weights, files, candidates, args.stride, args.threads)
    for s, (ade, fde, n, still) in scores.items():
        name = "none" if s is None else f"{s:g} m/s"
        print(f"standing_speed {name:>9}: {args.split} ADE {ade:.4f} FDE {fde:.4f} ({still} of {n} targets standing)")
    # Ties go to "none", then to the slower speed.
    best = min(scores, key=lambda s: (scores[s][0], -1.0 if s is None else s))
    print(f"chosen: {'none' if best is None else best}")
    if not args.dry_run:
        key = lambda s: "none" if s is None else f"{s:g}"  # noqa: E731
        record = {
            "chosen": best,
            "selected_on": args.split,
            "stride": args.stride,
            "files": [f.name for f in files],
            "ade": {key(s): round(v[0], 5) for s, v in scores.items()},
            "fde": {key(s): round(v[1], 5) for s, v in scores.items()},
        }
        same = scores_follow_decoding(args.weights, args.split, args.stride)
        set_standing_speed(args.weights, best, record, scores[best][:2] if same else None)
        print(f"wrote standing_speed = {best} to {args.weights}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
