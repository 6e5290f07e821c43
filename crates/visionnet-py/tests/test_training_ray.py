"""Data-parallel training of the PyTorch reference on Ray Train (two local workers, DDP over
gloo) for a few batches of a small folder of tracks files: the loss falls, it stays with the
single-process run at the same global batch and seed, the exported file loads in the engine,
and a single process resumes from the checkpoint the workers wrote. Skipped without torch."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
import visionnet_py as vn
from conftest import REPO, straight_scene

pytest.importorskip("torch", reason="PyTorch not installed: training reference skipped")
sys.path.insert(0, str(REPO / "training"))
from visionnet_ref import train  # noqa: E402


@pytest.fixture(scope="module")
def folder(tmp_path_factory, data_dir):
    """`train/` with two small files (in two sub-folders), `val/` with one."""
    root = tmp_path_factory.mktemp("tracks")
    for sub in ("train/a", "train/b", "val"):
        (root / sub).mkdir(parents=True)
    cuts = [("zara1/test/crowds_zara01.txt", "train/a/zara01.txt", 331),
            ("zara2/test/crowds_zara02.txt", "train/b/zara02.txt", 400),
            ("hotel/test/biwi_hotel.txt", "val/hotel.txt", 300)]
    for source, target, rows in cuts:
        lines = (data_dir / source).read_text().splitlines()[:rows]
        (root / target).write_text("\n".join(lines) + "\n")
    return root


def args(folder, run):
    return ["--data", str(folder), "--epochs", "1", "--val-every", "2", "--batch", "8",
            "--stride", "10", "--threads", "1", "--run-dir", str(run),
            "--out", str(run / "w.safetensors")]


def history(run):
    return json.loads((run / "history.json").read_text())


def test_two_workers_track_one_process(ray_local, folder, tmp_path):
    single, double = tmp_path / "single", tmp_path / "double"
    assert train.main(args(folder, single)) == 0
    assert train.main([*args(folder, double), "--ray-workers", "2"]) == 0
    one, two = history(single), history(double)
    assert [e["step"] for e in one] == [e["step"] for e in two] == [2, 4]
    for e1, e2 in zip(one, two):
        a, b = e1["losses"]["total"], e2["losses"]["total"]
        assert abs(a - b) < 0.02 * a, (a, b)
    assert two[-1]["losses"]["total"] < two[0]["losses"]["total"]  # the loss falls
    model = vn.Model(str(double / "w.safetensors"), threads=1)
    assert model.training["workers"] == 2
    future = model.predict(straight_scene(3))
    assert future.shape == (3, 12, 2) and np.isfinite(future).all()
    # The workers' checkpoint is the one --resume reads, also without Ray.
    assert (double / "last.pt").is_file()
    longer = [*args(folder, double), "--epochs", "1.5", "--resume"]
    assert train.main(longer) == 0
    assert [e["step"] for e in history(double)] == [2, 4, 6]


def test_held_out_fraction(folder):
    from visionnet_ref.splits import folder_split

    files = sorted((folder / "train").rglob("*.txt")) + [folder / "val" / "hotel.txt"]
    tr, va = folder_split(folder, 0.34, seed=0)
    assert len(va) == 1 and sorted(tr + va) == sorted(files)
    assert folder_split(folder, 0.34, seed=0) == (tr, va)
    tr2, va2 = folder_split(folder)
    assert [p.name for p in va2] == ["hotel.txt"] and len(tr2) == 2
