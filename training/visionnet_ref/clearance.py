"""Chooses a trained model's `clearance` (config key of format_version 7) on its val files.

The decoded positions of the targets of one scene are pushed apart until every two are at
least `clearance` metres apart at each future step and half-way between steps
(`crates/visionnet-core/src/separation.rs`, docs/DESIGN.md "Keeping the predictions apart").
The wider the clearance, the fewer predictions run into each other or into the others' true
paths (TrajNet++'s Col-I and Col-II), and the further some move from where their maps put
them. This tool predicts every val window once as the file decodes it without a clearance
(`visionnet_py.Model.predict`), applies each clearance of a grid with the engine's own rule
(`visionnet_py.keep_apart`), scores ADE, FDE and the collision rates (`visionnet_py.collisions`,
as `visionnet eval` counts them), and takes the widest clearance whose val ADE is within
`--ade-cost` (default 0.25%) of the ADE without one. Where the file has a `standing_speed`,
the targets standing still under it hold their place and a moving target makes the whole room
(`clearance_holds_standing`, format_version 8; `--no-hold` pushes every target alike, the rule
of format_version 7). The clearance goes into the file's `config` with the scores under
`training.clearance`; the network's weights are untouched. Torch-free.

    python3 -m visionnet_ref.clearance weights/visionnet-compact-zara1.safetensors --fold zara1
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import visionnet_py as vp

from .splits import fold_files
from .standing import standing_still
from .weights_file import recorded_val_stride, selector_parser, set_decoding, windows_of

REPO = Path(__file__).resolve().parents[2]
# The config key `clearance` came with format_version 7, `clearance_holds_standing` with 8.
CLEARANCE_FORMAT_VERSION = 7
HOLD_FORMAT_VERSION = 8
# The clearances tried (metres): from just over TrajNet++'s collision distance (0.2 m) up by 0.05 m.
GRID = tuple(round(0.25 + 0.05 * k, 2) for k in range(8))


def collect(weights: str | Path, files: list[Path], stride: int, threads: int | None):
    """`[(predicted [N, T, 2], truth [N, T, 2], standing [N])]`, one per val window of `files`
    at `stride`: the positions as the file decodes them without its `clearance`, the true
    futures, and which targets stand still under the file's `standing_speed` (none without
    one), the targets `clearance_holds_standing` holds."""
    with tempfile.TemporaryDirectory() as tmp:
        plain = Path(tmp) / "plain.safetensors"
        shutil.copyfile(weights, plain)
        set_clearance(plain, None, {"note": "scored without a clearance"})
        model = vp.Model(str(plain), threads=threads)
        speed, dt = model.config.get("standing_speed"), model.config["dt"]
        out = [(model.predict(history, widths), np.ascontiguousarray(future), standing_still(history, speed, dt))
               for history, future, widths in windows_of(model, files, stride)]
    if not out:
        raise ValueError(f"no windows in {[str(f) for f in files]} at stride {stride}")
    return out


def scores(windows, clearance: float | None, hold: bool = True) -> dict:
    """ADE, FDE, Col-I and Col-II (fractions of targets) of `windows` kept `clearance` apart
    (`None`: as predicted), the standing targets holding their place where `hold`."""
    errors, col_pred, col_gt = [], [], []
    for pred, truth, standing in windows:
        if clearance is not None:
            pred = vp.keep_apart(pred, clearance, held=standing if hold else None)
        errors.append(np.linalg.norm(pred - truth, axis=-1))
        a, b = vp.collisions(pred, truth)
        col_pred.append(a)
        col_gt.append(b)
    e = np.concatenate(errors)
    return {
        "ade": float(e.mean()),
        "fde": float(e[:, -1].mean()),
        "col_pred": float(np.concatenate(col_pred).mean()),
        "col_gt": float(np.concatenate(col_gt).mean()),
    }


def choose(table: dict[float | None, dict], ade_cost: float) -> float | None:
    """The widest clearance of `table` (scores by clearance, `None` the scores without one)
    whose ADE is within `ade_cost` (a fraction) of the ADE without one; `None` if there is
    none."""
    limit = table[None]["ade"] * (1.0 + ade_cost)
    fit = [c for c in table if c is not None and table[c]["ade"] <= limit]
    return max(fit) if fit else None


def set_clearance(
    path: str | Path,
    clearance: float | None,
    record: dict,
    val: tuple[float, float] | None = None,
    hold: bool = False,
) -> None:
    """Writes `clearance` into the file's config (removing the key for `None`), with
    `clearance_holds_standing` where `hold`, and `record` under `training.clearance`,
    atomically. Setting one lifts the file to format_version 7, the version that has the key
    (8 with `hold`). `val` replaces the training metadata's `val_ade`/`val_fde`."""
    if clearance is not None and not (np.isfinite(clearance) and clearance > 0):
        raise ValueError(f"clearance = {clearance} must be a positive distance in metres")

    def edit(config: dict) -> int | None:
        config.pop("clearance_holds_standing", None)
        if clearance is None:
            config.pop("clearance", None)
            return None
        config["clearance"] = float(clearance)
        if hold:
            if config.get("standing_speed") is None:
                raise ValueError("clearance_holds_standing needs the file's standing_speed")
            config["clearance_holds_standing"] = True
            return HOLD_FORMAT_VERSION
        return CLEARANCE_FORMAT_VERSION

    set_decoding(path, edit, "clearance", record, val)


def main(argv=None) -> int:
    ap = selector_parser(__doc__, REPO / "data" / "eth_ucy")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--ade-cost", type=float, default=0.0025,
                    help="the val ADE a clearance may add, as a fraction of the ADE without (default 0.0025)")
    ap.add_argument("--no-hold", action="store_true",
                    help="push standing targets like the others (format_version 7's rule)")
    ap.add_argument("--dry-run", action="store_true", help="print the scores, change nothing")
    args = ap.parse_args(argv)
    if args.split == "test":
        ap.error("the clearance is chosen on val or train, never on test")
    files = fold_files(args.data, args.fold, args.split)
    windows = collect(args.weights, files, args.stride, args.threads)
    hold = not args.no_hold and vp.Model(str(args.weights)).config.get("standing_speed") is not None
    table = {c: scores(windows, c, hold) for c in (None, *GRID)}
    chosen = choose(table, args.ade_cost)
    rule = "standing targets holding their place" if hold else "every target giving way"
    print(f"{args.split} at stride {args.stride}, {sum(len(p) for p, _, _ in windows)} targets, {rule}")
    for c, s in table.items():
        mark = " <- chosen" if c == chosen else ""
        name = "none" if c is None else f"{c:.2f} m"
        print(f"  {name:>7}  ADE {s['ade']:.4f} FDE {s['fde']:.4f}  "
              f"Col-I {100 * s['col_pred']:5.2f}%  Col-II {100 * s['col_gt']:5.2f}%{mark}")
    if not args.dry_run:
        record = {
            "chosen": chosen,
            "selected_on": args.split,
            "stride": args.stride,
            "files": [f.name for f in files],
            "ade_cost": args.ade_cost,
            "holds_standing": hold,
            "scores": [{"clearance": c, **{k: round(v, 5) for k, v in s.items()}} for c, s in table.items()],
        }
        # The val scores training recorded, re-taken as the file now decodes, on the windows
        # training validated on.
        val = None
        stride = recorded_val_stride(args.weights, args.split)
        if stride is not None:
            s = table[chosen] if stride == args.stride else scores(
                collect(args.weights, files, stride, args.threads), chosen, hold)
            val = (s["ade"], s["fde"])
            record["val_stride_scores"] = {"stride": stride, "ade": round(val[0], 5), "fde": round(val[1], 5)}
        set_clearance(args.weights, chosen, record, val, hold=hold and chosen is not None)
        print(f"wrote clearance = {chosen} ({rule}) to {args.weights}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
