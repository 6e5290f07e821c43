"""Reading and rewriting the metadata of a safetensors weights file without touching its tensors
(the decoding settings chosen on val: `decode_window`, `standing_speed`, `cv_blend`), and what the
selectors of those settings share: their command line and one engine pass per window."""

from __future__ import annotations

import argparse
import json
import os
import struct
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import visionnet_py as vp


def read_header(path: str | Path) -> tuple[dict, bytes]:
    """The safetensors header of `path` (parsed) and the tensor bytes that follow it."""
    data = Path(path).read_bytes()
    if len(data) < 8:
        raise ValueError(f"{path}: too short for a safetensors file")
    (n,) = struct.unpack("<Q", data[:8])
    if 8 + n > len(data):
        raise ValueError(f"{path}: header length {n} runs past the end of the file ({len(data)} bytes)")
    return json.loads(data[8 : 8 + n]), data[8 + n :]


def write_header(path: str | Path, header: dict, body: bytes) -> None:
    """Writes a safetensors file from its header (padded to 8 bytes) and tensor bytes,
    atomically: a temporary file beside `path` renamed over it."""
    raw = json.dumps(header, separators=(",", ":")).encode()
    raw += b" " * (-len(raw) % 8)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(struct.pack("<Q", len(raw)) + raw + body)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def set_decoding(
    path: str | Path,
    edit: Callable[[dict], int | None],
    key: str,
    record: dict,
    val: tuple[float, float] | None = None,
) -> None:
    """Rewrites the decoding settings of a VisionNet weights file, atomically: `edit(config)`
    changes the parsed config in place and returns the format_version the change needs (None:
    the file's own), `record` goes under `training[key]`, and `val`, the (ADE, FDE) of the new
    decoding on the windows training validated on, replaces `val_ade`/`val_fde`."""
    header, body = read_header(path)
    meta = header.get("__metadata__") or {}
    if meta.get("format") != "visionnet":
        raise ValueError(f"{path}: not a VisionNet weights file")
    config = json.loads(meta["config"])
    version = edit(config)
    if version is not None:
        meta["format_version"] = str(max(int(meta.get("format_version", "1")), version))
    training = json.loads(meta["training"])
    training[key] = record
    if val is not None:
        training["val_ade"], training["val_fde"] = val
    meta["config"] = json.dumps(config)
    meta["training"] = json.dumps(training)
    header["__metadata__"] = meta
    write_header(path, header, body)


def decode_only(config: dict) -> dict:
    """A copy of a model's `config` for `visionnet_py.decode` in a selector: the settings the
    engine applies to the decoded positions afterwards (`standing_speed`, `cv_blend`,
    `cv_blend_crowd`, `cv_blend_radius`, `clearance`, `clearance_holds_standing`) turned off, for
    the selector to apply itself."""
    cfg = dict(config)
    cfg.update(standing_speed=None, cv_blend=None, cv_blend_crowd=None, cv_blend_radius=None, clearance=None,
               clearance_holds_standing=False)
    return cfg


def selector_parser(description: str, data: Path) -> argparse.ArgumentParser:
    """The command line the decoding selectors (``decode_window``, ``standing``) share: the
    weights file to score and update, the fold, the data folder (default `data`), the split
    that decides and the window stride; each selector adds its own candidates after these."""
    ap = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("weights", type=Path, help="weights file to score and update in place")
    ap.add_argument("--fold", required=True, help="eth, hotel, univ, zara1, zara2 or general")
    ap.add_argument("--data", type=Path, default=data)
    ap.add_argument("--split", default="val", help="split that decides (default val; never test)")
    ap.add_argument("--stride", type=int, default=1, help="frames between window starts (default 1)")
    return ap


def recorded_val_stride(path: str | Path, split: str) -> int | None:
    """The window stride at which training validated, where the file records val scores there
    and a selector decides on `split` val (`None` otherwise): the windows on which a selector
    re-takes `val_ade`/`val_fde` as the file will decode."""
    meta = read_header(path)[0].get("__metadata__") or {}
    training = json.loads(meta.get("training", "{}"))
    if split == "val" and "val_ade" in training and training.get("val_stride"):
        return int(training["val_stride"])
    return None


def scores_follow_decoding(path: str | Path, split: str, stride: int) -> bool:
    """Whether the file's recorded `val_ade`/`val_fde` were taken on the windows a selector
    scored (`split` val at the stride training validated at), so that the chosen decoding's
    scores replace them."""
    return recorded_val_stride(path, split) == stride


def windows_of(model: vp.Model, files: list[Path], stride: int) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Every window of `files` at `stride`, with the model's `t_obs`, `t_pred` and default width:
    `(history [N, T_obs, 2], future [N, T, 2], widths [N])`."""
    cfg = model.config
    t_obs = cfg["t_obs"]
    for f in files:
        tracks = vp.read_tracks(str(f))
        for win in vp.windows(tracks, t_obs=t_obs, t_pred=cfg["t_pred"], stride=stride, default_width=cfg["width"]):
            pos = win["positions"]
            yield np.ascontiguousarray(pos[:, :t_obs]), pos[:, t_obs:], win["widths"]


def forward_windows(model: vp.Model, files: list[Path], stride: int) -> Iterator[tuple[np.ndarray, np.ndarray, dict]]:
    """Every window of `files` at `stride` ([`windows_of`]) run through the engine once:
    `(history [N, T_obs, 2], future [N, T, 2], out)`, `out` the window's `model.forward` dict."""
    for history, future, widths in windows_of(model, files, stride):
        yield history, future, model.forward(history, widths)
