"""`python -m visionnet_py.batch` on a local Ray instance (2 CPUs, one per test session) over a
small corpus cut from data/eth_ucy, in both file formats, with one malformed file: the
predictions equal `visionnet predict --format json` on each file, the metrics equal
`visionnet eval --json` on the same files, the bad file is reported with its line, and a
rerun into the same folder leaves the same rows."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import visionnet_py as vn
from conftest import REPO
from visionnet_py import batch

GOOD = ["zara01.txt", "csv/hotel.csv", "nested/deeper/zara02.txt"]
BAD = "csv/bad.csv"


def first_frames(path: Path, frames: int) -> list[str]:
    """The lines of an ETH/UCY file whose frame is among its first `frames` unique frames."""
    lines = path.read_text().splitlines()
    keep = sorted({float(line.split()[0]) for line in lines})[:frames]
    return [line for line in lines if float(line.split()[0]) <= keep[-1]]


@pytest.fixture(scope="session")
def corpus(tmp_path_factory, data_dir) -> Path:
    """Three small tracks files (two whitespace, one CSV with text ids and widths) in nested
    folders, and one CSV with a bad number on line 3."""
    root = tmp_path_factory.mktemp("corpus")
    for sub in ("csv", "nested/deeper"):
        (root / sub).mkdir(parents=True)
    zara1 = first_frames(data_dir / "zara1" / "test" / "crowds_zara01.txt", 40)
    (root / GOOD[0]).write_text("\n".join(zara1) + "\n")
    hotel = first_frames(data_dir / "hotel" / "test" / "biwi_hotel.txt", 55)
    rows = ["frame,agent_id,x,y,width"]
    for k, line in enumerate(hotel):
        f, a, x, y = line.split()
        width = "" if k % 3 else "0.6"
        rows.append(f"{int(float(f))},ped_{int(float(a))},{x},{y},{width}")
    (root / GOOD[1]).write_text("\n".join(rows) + "\n")
    zara2 = first_frames(data_dir / "zara2" / "test" / "crowds_zara02.txt", 40)
    (root / GOOD[2]).write_text("\n".join(zara2) + "\n")
    (root / BAD).write_text("frame,agent_id,x,y\n0,a,1.0,2.0\n10,a,abc,2.0\n")
    (root / ".hidden.txt").write_text("not a tracks file\n")
    return root


def read_predictions(out: Path):
    import pyarrow.parquet as pq

    table = pq.read_table(out / batch.PREDICTIONS).to_pandas()
    return table.sort_values(["file", "frame", "agent_id"]).reset_index(drop=True)


@pytest.fixture(scope="session")
def predicted(ray_local, corpus, tmp_path_factory):
    out = tmp_path_factory.mktemp("predicted")
    rc = batch.main(["predict", str(corpus), "--out", str(out), "--workers", "2",
                     "--no-progress"])
    return rc, out


def test_import_does_not_import_ray():
    code = "import sys, visionnet_py; sys.exit('ray' in sys.modules or 'pyarrow' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_inputs_are_found_recursively(corpus):
    files = batch.find_inputs([str(corpus)])
    assert sorted(Path(f).relative_to(corpus).as_posix() for f in files) == sorted([*GOOD, BAD])
    # a list of files, one named twice, counts each once
    listed = [str(corpus / GOOD[0]), str(corpus / GOOD[0]), str(corpus / BAD)]
    assert batch.find_inputs(listed) == listed[1:]
    with pytest.raises(FileNotFoundError, match="missing.txt"):
        batch.find_inputs([str(corpus / "missing.txt")])


def test_predictions_equal_visionnet_predict(predicted, corpus, cli):
    rc, out = predicted
    assert rc == 1  # the bad file
    table = read_predictions(out)
    assert set(table.columns) == {"file", "frame", "agent_id", "x", "y"}
    assert sorted(table["file"].unique()) == sorted(str(corpus / g) for g in GOOD)
    for name in GOOD:
        path = corpus / name
        run = subprocess.run([str(cli), "predict", str(path), "--format", "json"],
                             capture_output=True, text=True, check=True)
        expected = json.loads(run.stdout)
        rows = table[table["file"] == str(path)]
        assert len(rows) == len(expected["agents"]) * len(expected["predicted_frames"])
        for agent in expected["agents"]:
            mine = rows[rows["agent_id"] == str(agent["agent_id"])].sort_values("frame")
            assert mine["frame"].tolist() == expected["predicted_frames"]
            want = np.array(agent["predicted"])
            np.testing.assert_allclose(mine[["x", "y"]].to_numpy(), want, rtol=0, atol=1e-6)


def test_bad_file_is_reported_and_good_files_written(predicted, corpus):
    import pyarrow.parquet as pq

    rc, out = predicted
    errors = pq.read_table(out / "errors.parquet").to_pylist()
    assert errors == [{"file": str(corpus / BAD),
                       "error": f"{corpus / BAD}:3: x: `abc` is not a number"}]
    assert len(list((out / batch.PREDICTIONS).glob("*.parquet"))) == len(GOOD)


def test_rerun_leaves_the_same_rows(predicted, corpus, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(predicted[1], out)
    before = read_predictions(out)
    # What a crash can leave: a worker's unfinished temporary file, the output of a file
    # that is no longer an input.
    (out / batch.PREDICTIONS / ".zara01.txt-0.parquet.tmp123").write_bytes(b"partial")
    stale = out / batch.PREDICTIONS / "gone.txt-000000000000.parquet"
    (out / batch.PREDICTIONS / f"{batch.output_key(str(corpus / GOOD[0]))}.parquet").replace(stale)
    assert batch.main(["predict", str(corpus), "--out", str(out), "--no-progress"]) == 1
    after = read_predictions(out)
    assert not stale.exists()
    assert before.equals(after)


class DiesOnce(batch.FileWorker):
    """A worker whose process dies on the first file it is given, once per `marker`."""

    marker = ""

    def one(self, path):
        if not os.path.exists(self.marker):
            Path(self.marker).write_text(path)
            os._exit(1)
        return super().one(path)


def test_a_worker_that_dies_is_retried(predicted, corpus, tmp_path):
    import ray.cloudpickle

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    DiesOnce.marker = str(tmp_path / "died")
    out = tmp_path / "out"
    files = batch.find_inputs([str(corpus)])
    result = batch.run("predict", files, out, workers=2, progress=False, worker=DiesOnce)
    assert (tmp_path / "died").exists()
    assert [e[0] for e in result["errors"]] == [str(corpus / BAD)]
    assert read_predictions(out).equals(read_predictions(predicted[1]))


def test_evaluate_equals_visionnet_eval(ray_local, corpus, cli, tmp_path, capsys):
    import pyarrow.parquet as pq

    data = tmp_path / "data"
    (data / "corpus" / "test").mkdir(parents=True)
    for name in GOOD:
        os.symlink(corpus / name, data / "corpus" / "test" / Path(name).name)
    run = subprocess.run(
        [str(cli), "eval", "--data", str(data), "--fold", "corpus", "--json", "--modes", "3"],
        capture_output=True, text=True, check=True)
    expected = json.loads(run.stdout)
    out = tmp_path / "out"
    files = [str(corpus / g) for g in GOOD] + [str(corpus / BAD)]
    assert batch.main(["evaluate", *files, "--out", str(out), "--no-progress",
                       "--modes", "3"]) == 1
    printed = capsys.readouterr().out
    rows = {r["file"]: r for r in pq.read_table(out / "metrics.parquet").to_pylist()}
    by_name = {Path(f).name: r for f, r in rows.items() if f != "all"}
    assert len(by_name) == len(GOOD)
    for want in [*expected["files"], expected["overall"]]:
        got = rows["all"] if want["file"] == "all" else by_name[want["file"]]
        assert got["windows"] == want["windows"] and got["targets"] == want["targets"]
        for key in batch.FLOAT_COLUMNS:
            assert math.isclose(got[key], want[key], rel_tol=1e-12, abs_tol=1e-12), key
    # `--modes 3` reached the evaluation: the best of three is below the single prediction.
    assert rows["all"]["min_ade"] < rows["all"]["ade"]
    assert f"{expected['overall']['ade']:.4f}" in printed.splitlines()[-1]
    errors = pq.read_table(out / "errors.parquet").to_pylist()
    assert [e["file"] for e in errors] == [str(corpus / BAD)]


def test_cli_joins_a_running_cluster(ray_local, corpus, tmp_path):
    """The command line, as a separate driver joining the session's Ray instance."""
    address = ray_local.get_runtime_context().gcs_address
    out = tmp_path / "out"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    run = subprocess.run(
        [sys.executable, "-m", "visionnet_py.batch", "predict", str(corpus / GOOD[0]),
         "--out", str(out), "--address", address, "--workers", "1", "--no-progress"],
        capture_output=True, text=True, env=env, cwd=REPO, timeout=300)
    assert run.returncode == 0, run.stderr
    assert "1 of 1 file(s) predicted" in run.stdout
    assert len(list((out / batch.PREDICTIONS).glob("*.parquet"))) == 1


def test_usage_errors_exit_2(tmp_path, capsys):
    assert batch.main(["predict", str(tmp_path / "nothing"), "--out", str(tmp_path)]) == 2
    assert "nothing: no such file or folder" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        batch.main(["predict", str(tmp_path), "--out", str(tmp_path), "--workers", "0"])
    assert e.value.code == 2


def test_modes_rows(corpus):
    """With `--modes K`, K rows per agent and step, numbered from 1 as `visionnet predict
    --modes K` numbers them: mode 1 the prediction without modes, the probabilities of an
    agent's modes summing to 1 and equal at every step."""
    path = str(corpus / GOOD[0])
    model = vn.Model(threads=1)
    single = batch.predict_file(model, path)
    multi = batch.predict_file(model, path, modes=3)
    n = len(single["x"])
    assert len(multi["x"]) == 3 * n
    assert multi["mode"].tolist() == [1, 2, 3] * n
    np.testing.assert_array_equal(multi["x"][::3], single["x"])
    np.testing.assert_array_equal(multi["y"][::3], single["y"])
    assert multi["agent_id"][::3].tolist() == single["agent_id"].tolist()
    sums = multi["probability"].reshape(n, 3).sum(axis=1)
    np.testing.assert_allclose(sums, np.ones(n), atol=1e-9)
