"""The bindings give the numbers of the `visionnet` command line on the same input."""

from __future__ import annotations

import csv
import io
import json
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import visionnet_py as vn
from conftest import straight_scene


def run(cli: Path, *args: str) -> str:
    done = subprocess.run([str(cli), *args], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, f"visionnet {' '.join(args)} failed:\n{done.stderr}"
    return done.stdout


def test_predict_matches_cli(cli: Path, tmp_path: Path, model: vn.Model) -> None:
    history = straight_scene(4, seed=21)
    path = tmp_path / "scene.csv"
    rows = ["frame,agent_id,x,y"]
    for t in range(8):
        for a in range(4):
            rows.append(f"{t * 10},{a},{float(history[a, t, 0])!r},{float(history[a, t, 1])!r}")
    path.write_text("\n".join(rows) + "\n")

    text = run(cli, "predict", str(path), "--format", "csv", "--threads", "1")
    reader = csv.reader(io.StringIO(text))
    tracks: dict[int, list[tuple[int, float, float]]] = {}
    for row in reader:
        if not row or not row[0].strip().lstrip("-").isdigit():
            continue  # header or blank line
        frame, agent, x, y = int(row[0]), int(row[1]), float(row[2]), float(row[3])
        tracks.setdefault(agent, []).append((frame, x, y))
    assert sorted(tracks) == [0, 1, 2, 3]
    cli_positions = np.array([[p[1:] for p in sorted(tracks[a])] for a in range(4)])
    ours = model.predict(history)
    assert cli_positions.shape == ours.shape
    np.testing.assert_allclose(ours, cli_positions, atol=1e-4, rtol=0)


def overall_of(report: Any, fold: str) -> dict[str, Any]:
    """The report of `fold` from the CLI's JSON (one report, or a list of them)."""
    if isinstance(report, list):
        report = next(r for r in report if r.get("fold") == fold)
    return report


def test_eval_cv_matches_cli(cli: Path, data_dir: Path) -> None:
    text = run(cli, "eval", "--data", str(data_dir), "--fold", "zara1", "--model", "cv", "--json")
    theirs = overall_of(json.loads(text), "zara1")
    ours = vn.evaluate(data_dir, "zara1", model="cv")
    for key in ("windows", "targets"):
        assert ours["overall"][key] == theirs["overall"][key], key
    for key in ("ade", "fde"):
        assert ours["overall"][key] == pytest.approx(theirs["overall"][key], rel=1e-12), key
    assert [f["file"] for f in ours["files"]] == [f["file"] for f in theirs["files"]]
    for a, b in zip(ours["files"], theirs["files"]):
        assert a["ade"] == pytest.approx(b["ade"], rel=1e-12)
