"""Averages weights files of one training run (snapshots of the same trajectory) and keeps the
average where it wins on val. Torch-free.

Every tensor is the equal-weight mean of the inputs' (float32, summed in float64), BatchNorm's
running statistics included: the snapshots are close (stages of one run, taken on from one
another), so their statistics are too. The inputs must share the config (the decoding
settings aside: the last input's are kept, and every input is scored decoded that way) and
every tensor name and shape. Each input and the average are scored on the fold's `val/`
split with the engine's evaluator at `--val-stride` (10, as training validates), and the
average is written to `--out` only where its val ADE is lower than every input's (`--force`
writes it anyway). The written file keeps the last input's training metadata (list the
stages in order: the last is the run's latest), with `val_ade`/`val_fde` of the average and
a `soup` record (each source's file name, epochs and val scores).

    python3 -m visionnet_ref.soup run/stage5.safetensors run/stage6.safetensors \\
        --fold eth --out weights/visionnet-compact-eth.safetensors

Pick the inputs before scoring them (the shipped snapshot and its neighbouring stages): val
decides among what was tried, test is scored afterwards, never here.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import visionnet_py as vp

from .clearance import set_clearance
from .cv_blend import set_cv_blend
from .decode_window import set_decode_window
from .splits import fold_files, val_data_dir
from .standing import set_standing_speed
from .weights_file import read_header, write_header

REPO = Path(__file__).resolve().parents[2]
DECODING_KEYS = (
    "decode_window", "decode_centre", "standing_speed", "cv_blend", "cv_blend_crowd", "cv_blend_radius", "clearance",
    "clearance_holds_standing",
)


def decoding_of(config: dict) -> dict:
    """The decoding settings of a config (`decode_centre` absent, format_version 1: argmax;
    `standing_speed` absent, before version 5, `cv_blend`, before version 6, and `clearance`,
    before version 7: none; `clearance_holds_standing`, before version 8: false; `cv_blend_crowd`
    and `cv_blend_radius`, before version 9: none)."""
    return {
        "decode_window": config["decode_window"],
        "decode_centre": config.get("decode_centre", "argmax"),
        "standing_speed": config.get("standing_speed"),
        "cv_blend": config.get("cv_blend"),
        "cv_blend_crowd": config.get("cv_blend_crowd"),
        "cv_blend_radius": config.get("cv_blend_radius"),
        "clearance": config.get("clearance"),
        "clearance_holds_standing": bool(config.get("clearance_holds_standing", False)),
    }


def read_weights(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """The tensors (float32 arrays by name) and the `__metadata__` of a VisionNet weights file."""
    header, body = read_header(path)
    meta = header.pop("__metadata__", None) or {}
    if meta.get("format") != "visionnet":
        raise ValueError(f"{path}: not a VisionNet weights file (metadata format = {meta.get('format')!r})")
    tensors = {}
    for name, info in header.items():
        if not isinstance(info, dict):
            raise ValueError(f"{path}: tensor {name}: malformed entry {info!r}")
        if info.get("dtype") != "F32":
            raise ValueError(f"{path}: tensor {name}: dtype {info.get('dtype')}, expected F32")
        try:
            start, end = (int(v) for v in info["data_offsets"])
            shape = tuple(int(v) for v in info["shape"])
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"{path}: tensor {name}: malformed entry {info!r}") from None
        if not 0 <= start <= end <= len(body) or end - start != 4 * int(np.prod(shape, dtype=np.int64)):
            raise ValueError(f"{path}: tensor {name}: data offsets {start}..{end} do not hold shape {shape}")
        tensors[name] = np.frombuffer(body, dtype="<f4", count=(end - start) // 4, offset=start).reshape(shape)
    return tensors, meta


def write_weights(path: str | Path, tensors: dict[str, np.ndarray], meta: dict[str, str]) -> None:
    """Writes a safetensors file (tensors in name order; atomically, by rename)."""
    header: dict = {"__metadata__": meta}
    parts, offset = [], 0
    for name in sorted(tensors):
        raw = np.ascontiguousarray(tensors[name], dtype="<f4").tobytes()
        header[name] = {"dtype": "F32", "shape": list(tensors[name].shape), "data_offsets": [offset, offset + len(raw)]}
        parts.append(raw)
        offset += len(raw)
    write_header(path, header, b"".join(parts))


def average(paths: list[str | Path]) -> tuple[dict[str, np.ndarray], list[dict[str, str]]]:
    """The equal-weight mean of the files' tensors, and each file's metadata."""
    if len(paths) < 2:
        raise ValueError(f"averaging needs at least two weights files, got {len(paths)}")
    loaded = [read_weights(p) for p in paths]
    first, meta0 = loaded[0]
    config0 = json.loads(meta0["config"])
    for p, (tensors, meta) in zip(paths[1:], loaded[1:]):
        config = json.loads(meta["config"])
        # The decoding settings are not weights; the written file takes the last input's.
        diff = sorted(k for k in set(config) | set(config0)
                      if config.get(k) != config0.get(k) and k not in DECODING_KEYS)
        if diff:
            raise ValueError(f"{p}: config differs from {paths[0]} in {diff}")
        if set(tensors) != set(first):
            raise ValueError(f"{p}: tensors differ from {paths[0]}: only here {sorted(set(tensors) - set(first))}, "
                             f"missing {sorted(set(first) - set(tensors))}")
        for name, t in tensors.items():
            if t.shape != first[name].shape:
                raise ValueError(f"{p}: tensor {name} has shape {t.shape}, {paths[0]} has {first[name].shape}")
    mean = {name: (sum(t[name].astype(np.float64) for t, _ in loaded) / len(loaded)).astype(np.float32)
            for name in first}
    return mean, [m for _, m in loaded]


def score_val(weights: str | Path, val_dir: tuple[Path, str], stride: int, threads: int | None) -> dict:
    """The engine's ADE/FDE of `weights` on the val folder of `splits.val_data_dir`."""
    report = vp.evaluate(str(val_dir[0]), val_dir[1], model="visionnet", weights=str(weights), stride=stride,
                         threads=threads)
    return report["overall"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("weights", nargs="+", type=Path, help="two or more weights files of one run")
    ap.add_argument("--fold", required=True, help="eth, hotel, univ, zara1, zara2 or general (whose val/ decides)")
    ap.add_argument("--out", type=Path, required=True, help="where the average is written if it wins")
    ap.add_argument("--data", type=Path, default=REPO / "data" / "eth_ucy")
    ap.add_argument("--val-stride", type=int, default=10, help="frames between val windows (default 10)")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--force", action="store_true", help="write the average even where an input scores lower")
    args = ap.parse_args(argv)
    if len(args.weights) < 2:
        ap.error("give at least two weights files")
    try:
        mean, metas = average(args.weights)
    except (OSError, ValueError) as e:
        raise SystemExit(f"error: {e}") from None
    last_config = json.loads(metas[-1]["config"])
    decoding = decoding_of(last_config)
    training = json.loads(metas[-1].get("training", "{}"))
    with tempfile.TemporaryDirectory() as tmp:
        val_dir = val_data_dir(Path(tmp), fold_files(args.data, args.fold, "val"))
        # Every input is scored decoded as the average will be (the last input's settings).
        scores = []
        for k, (p, meta) in enumerate(zip(args.weights, metas)):
            config = json.loads(meta["config"])
            scored = p
            if decoding_of(config) != decoding:
                scored = Path(tmp) / f"input-{k}.safetensors"
                shutil.copyfile(p, scored)
                note = {"note": "scored as the last input"}
                set_decode_window(scored, decoding["decode_window"], note, decoding["decode_centre"])
                set_standing_speed(scored, decoding["standing_speed"], note)
                set_cv_blend(scored, decoding["cv_blend"], note, crowd=decoding["cv_blend_crowd"],
                             radius=decoding["cv_blend_radius"])
                set_clearance(scored, decoding["clearance"], note, hold=decoding["clearance_holds_standing"])
            s = score_val(scored, val_dir, args.val_stride, args.threads)
            scores.append(s)
            note = " (decoded as the last input)" if scored != p else ""
            print(f"{p}: val ADE {s['ade']:.5f} FDE {s['fde']:.5f} ({s['targets']} targets){note}")
        sources = [{"file": p.name, "epochs": json.loads(m.get("training", "{}")).get("epochs"),
                    "val_ade": round(s["ade"], 5), "val_fde": round(s["fde"], 5)}
                   for p, m, s in zip(args.weights, metas, scores)]
        trial = Path(tmp) / "average.safetensors"
        write_weights(trial, mean, metas[-1])
        s = score_val(trial, val_dir, args.val_stride, args.threads)
        print(f"average of {len(args.weights)}: val ADE {s['ade']:.5f} FDE {s['fde']:.5f} ({s['targets']} targets)")
        best_input = min(x["ade"] for x in scores)
        if s["ade"] >= best_input and not args.force:
            print(f"not written: an input scores {best_input:.5f} on val")
            return 0
        training.update({"val_ade": s["ade"], "val_fde": s["fde"], "val_stride": args.val_stride,
                         "soup": {"sources": sources, "fold": args.fold, "val_stride": args.val_stride}})
        meta = {**metas[-1], "training": json.dumps(training)}
        write_weights(args.out, mean, meta)
    print(f"wrote the average to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
