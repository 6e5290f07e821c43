"""Chooses a trained model's decoder window (SPEC §7, config `decode_window` and
`decode_centre`) on its val files.

The decoder takes the argmax cell of each future step's logits, then the expectation of the
softmax over the `decode_window x decode_window` cells around it (SPEC default 7), the window
centred on the argmax cell (`decode_centre` `argmax`) or moved onto its own expectation
(`mean`; docs/DESIGN.md). Both are decoding settings, not weights: this tool runs the engine
once per val window (`visionnet_py.Model.forward`), decodes the logits with every candidate
(`visionnet_py.decode`; the targets standing still under the file's `standing_speed` by constant
velocity and the positions mixed by its `cv_blend`, as the engine predicts them), and writes
the one with the lowest val ADE into the file's `config`,
with the scores under `training.decode_window`. The weights are untouched. Torch-free.

    python3 -m visionnet_ref.decode_window weights/visionnet-compact-zara1.safetensors --fold zara1
    python3 -m visionnet_ref.decode_window weights/visionnet-compact.safetensors --fold general \
        --candidates 7 --centres argmax,mean
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import visionnet_py as vp

from .cv_blend import blend
from .splits import fold_files
from .standing import with_standing
from .weights_file import (
    decode_only,
    forward_windows,
    read_header,
    scores_follow_decoding,
    selector_parser,
    set_decoding,
    write_header,
)

__all__ = ["read_header", "score_windows", "set_decode_window", "write_header"]

REPO = Path(__file__).resolve().parents[2]
CANDIDATES = (5, 7, 9, 11, 13, 15, 19, 25)
CENTRES = ("argmax", "mean")
# The config key `decode_centre` came with format_version 2.
CENTRE_FORMAT_VERSION = 2


def score_windows(
    weights: str | Path, files: list[Path], candidates: tuple[int, ...], stride: int, threads: int | None,
    centres: tuple[str, ...] = ("argmax",),
) -> dict[tuple[int, str], tuple[float, float, int]]:
    """`{(window, centre): (ADE, FDE, targets)}` of the model on the windows of `files` at `stride`."""
    model = vp.Model(str(weights), threads=threads)
    mix, standing = model.config.get("cv_blend"), model.config.get("standing_speed")
    crowd, radius = model.config.get("cv_blend_crowd"), model.config.get("cv_blend_radius")
    cfg = decode_only(model.config)
    keys = [(k, c) for k in candidates for c in centres]
    errors: dict[tuple[int, str], list[np.ndarray]] = {key: [] for key in keys}
    for history, future, out in forward_windows(model, files, stride):
        for k, c in keys:
            pred = vp.decode(out["logits"], out["origin"], out["heading"],
                             config={**cfg, "decode_window": k, "decode_centre": c},
                             advance=out.get("advance"))
            # As the file decodes: its standing targets by constant velocity, then its mix
            # with constant velocity.
            pred = blend(with_standing(pred, history, standing, cfg["dt"]), history, mix, crowd, radius)
            errors[(k, c)].append(np.linalg.norm(pred - future, axis=-1))
    scores = {}
    for k, parts in errors.items():
        if not parts:
            raise ValueError(f"no windows in {[str(f) for f in files]} at stride {stride}")
        e = np.concatenate(parts)
        scores[k] = (float(e.mean()), float(e[:, -1].mean()), int(e.shape[0]))
    return scores


def set_decode_window(path: str | Path, window: int, record: dict, centre: str | None = None,
                      val: tuple[float, float] | None = None) -> None:
    """Writes `window` (and `centre`, unless None) into the file's config and `record` under
    `training.decode_window` (atomically: a temporary file renamed over the original). Writing
    the centre key lifts the file to format_version 2, the version that has it. `val`, the
    (ADE, FDE) of the chosen decoding on the windows training validated on, replaces the
    training metadata's `val_ade`/`val_fde`."""
    if window < 1 or window % 2 == 0:
        raise ValueError(f"decode_window = {window} must be odd and positive")
    if centre is not None and centre not in CENTRES:
        raise ValueError(f"decode_centre = {centre!r} must be one of {CENTRES}")

    def edit(config: dict) -> int | None:
        config["decode_window"] = window
        # A version 1 file that keeps the argmax centring stays version 1.
        if centre is not None and (centre != "argmax" or "decode_centre" in config):
            config["decode_centre"] = centre
            return CENTRE_FORMAT_VERSION
        return None

    set_decoding(path, edit, "decode_window", record, val)


def main(argv=None) -> int:
    ap = selector_parser(__doc__, REPO / "data" / "eth_ucy")
    ap.add_argument("--candidates", default=",".join(map(str, CANDIDATES)), help="odd windows to try")
    ap.add_argument("--centres", default=None,
                    help="window centrings to try, comma-separated: argmax, mean (default: the file's own)")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--dry-run", action="store_true", help="print the scores, change nothing")
    args = ap.parse_args(argv)
    if args.split == "test":
        ap.error("the decoder window is chosen on val or train, never on test")
    try:
        candidates = tuple(int(c) for c in args.candidates.split(","))
    except ValueError:
        ap.error(f"--candidates: expected comma-separated integers, got {args.candidates!r}")
    if any(c < 1 or c % 2 == 0 for c in candidates):
        ap.error(f"--candidates: every window must be odd and positive, got {candidates}")
    meta = read_header(args.weights)[0].get("__metadata__") or {}
    if args.centres is None:
        centres = (json.loads(meta.get("config", "{}")).get("decode_centre", "argmax"),)
    else:
        centres = tuple(c.strip() for c in args.centres.split(","))
    if any(c not in CENTRES for c in centres):
        ap.error(f"--centres: each must be one of {CENTRES}, got {centres}")
    files = fold_files(args.data, args.fold, args.split)
    scores = score_windows(args.weights, files, candidates, args.stride, args.threads, centres)
    for (k, c), (ade, fde, n) in scores.items():
        print(f"decode_window {k:>2} {c:>6}: {args.split} ADE {ade:.4f} FDE {fde:.4f} ({n} targets)")
    # Ties go to the smaller window and then to the earlier centre of --centres.
    best = min(scores, key=lambda key: (scores[key][0], key[0], centres.index(key[1])))
    print(f"chosen: {best[0]} {best[1]}")
    if not args.dry_run:
        record = {
            "chosen": best[0],
            "centre": best[1],
            "selected_on": args.split,
            "stride": args.stride,
            "files": [f.name for f in files],
            "ade": {f"{k} {c}": round(v[0], 5) for (k, c), v in scores.items()},
            "fde": {f"{k} {c}": round(v[1], 5) for (k, c), v in scores.items()},
        }
        # The file's val scores follow its decoding where they were taken on the same windows.
        same = scores_follow_decoding(args.weights, args.split, args.stride)
        set_decode_window(args.weights, best[0], record, best[1], scores[best][:2] if same else None)
        print(f"wrote decode_window = {best[0]}, decode_centre = {best[1]} to {args.weights}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
