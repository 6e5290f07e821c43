"""Which tracks files make a split (torch-free, so the engine-only tools can use it).

`fold_files(data, fold, split)` gives a fold's files; the fold `general` is the union of the
distinct `*_train.txt` (or `*_val.txt`) files of all folds. `val_data_dir` lays validation
files out where the engine's evaluator (which scores a fold's `test/`) finds them.
"""

from __future__ import annotations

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


def val_data_dir(parent: Path, files: list[Path]) -> tuple[Path, str]:
    """A data folder `parent/valdata` whose one fold `val` has `files` as its `test/` split
    (links), so the engine's evaluator scores them: `visionnet_py.evaluate(root, fold, ...)`
    with the returned `(root, fold)`."""
    root = parent / "valdata"
    test = root / "val" / "test"
    if test.exists():
        shutil.rmtree(test)
    test.mkdir(parents=True)
    for f in files:
        (test / f.name).symlink_to(f.resolve())
    return root, "val"
