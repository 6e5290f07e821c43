"""Which tracks files make a split (torch-free, so the engine-only tools can use it).

`fold_files(data, fold, split)` gives a fold's files; the fold `general` is the union of the
distinct `*_train.txt` (or `*_val.txt`) files of all folds. `folder_split(data, fraction)`
gives the train and val files of any folder of tracks files: its `train/` and `val/`, or a
held-out fraction of all its files. `val_data_dir` lays validation files out where the
engine's evaluator (which scores a fold's `test/`) finds them.
"""

from __future__ import annotations

import random
import shutil
from pathlib import Path


def fold_files(data: Path, fold: str, split: str) -> list[Path]:
    """Tracks files of `data/fold/split`, or for `general` the distinct files of every fold."""
    if fold != "general":
        files = sorted(p for p in (data / fold / split).iterdir() if p.is_file())
        if not files:
            raise FileNotFoundError(f"{data / fold / split}: no tracks files")
        return files
    by_name: dict[str, Path] = {}
    for fold_dir in sorted(p for p in data.iterdir() if p.is_dir()):
        split_dir = fold_dir / split
        if split_dir.is_dir():
            for p in sorted(split_dir.iterdir()):
                if p.is_file() and p.name.endswith(f"_{split}.txt"):
                    by_name.setdefault(p.name, p)
    if not by_name:
        raise FileNotFoundError(f"{data}: no *_{split}.txt files under any fold")
    return [by_name[k] for k in sorted(by_name)]


def tracks_files(folder: Path) -> list[Path]:
    """The files under `folder`, searched recursively, hidden entries skipped, sorted."""
    return sorted(
        p for p in folder.rglob("*")
        if p.is_file() and not any(part.startswith(".") for part in p.relative_to(folder).parts)
    )


def folder_split(data: Path, val_fraction: float | None = None, seed: int = 0) -> tuple[list[Path], list[Path]]:
    """Train and val files of a folder of tracks files: those under `data/train` and `data/val`
    where both exist (and `val_fraction` is None), else every file under `data` with a held-out
    `val_fraction` of them (at least one, drawn with `seed`) as val."""
    if val_fraction is None:
        if not ((data / "train").is_dir() and (data / "val").is_dir()):
            raise FileNotFoundError(f"{data}: no train/ and val/ folders (give a held-out fraction of the files "
                                    "with --val-fraction, or --fold for the ETH/UCY folds)")
        train, val = tracks_files(data / "train"), tracks_files(data / "val")
        for name, files in (("train", train), ("val", val)):
            if not files:
                raise FileNotFoundError(f"{data / name}: no tracks files")
        return train, val
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction {val_fraction}: must be in (0, 1)")
    files = tracks_files(data)
    if len(files) < 2:
        raise FileNotFoundError(f"{data}: {len(files)} tracks file(s), at least 2 needed to hold some out")
    order = list(range(len(files)))
    random.Random(seed).shuffle(order)
    n_val = min(len(files) - 1, max(1, round(val_fraction * len(files))))
    held = set(order[:n_val])
    return ([f for k, f in enumerate(files) if k not in held], [f for k, f in enumerate(files) if k in held])


def val_data_dir(parent: Path, files: list[Path]) -> tuple[Path, str]:
    """A data folder `parent/valdata` whose one fold `val` has `files` as its `test/` split
    (links), so the engine's evaluator scores them: `visionnet_py.evaluate(root, fold, ...)`
    with the returned `(root, fold)`."""
    root = parent / "valdata"
    test = root / "val" / "test"
    if test.exists():
        shutil.rmtree(test)
    test.mkdir(parents=True)
    for k, f in enumerate(files):
        link = test / f.name
        if link.exists() or link.is_symlink():  # files of the same name from different folders
            link = test / f"{k}-{f.name}"
        link.symlink_to(f.resolve())
    return root, "val"
