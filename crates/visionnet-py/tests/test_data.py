"""Tracks files, Social-GAN windows and fold evaluation."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import visionnet_py as vn

WEIGHTS = Path(__file__).resolve().parents[3] / "weights"


def write_walkers(path: Path, frames: int = 25, agents: int = 3, width: bool = False) -> Path:
    lines = ["frame,agent_id,x,y" + (",width" if width else "")]
    for f in range(frames):
        for a in range(agents):
            row = f"{f * 10},{a},{0.4 * f},{a - 0.1 * f}"
            lines.append(row + (f",{0.3 + 0.1 * a}" if width else ""))
    path.write_text("\n".join(lines) + "\n")
    return path


def test_read_tracks_columns(tmp_path: Path) -> None:
    tracks = vn.read_tracks(write_walkers(tmp_path / "w.csv"))
    assert len(tracks) == 75 and tracks.frame_step == 10
    assert tracks["frame"].dtype == np.int64 and tracks["agent_id"].dtype == np.int64
    assert tracks.x.dtype == np.float64 and tracks.y.shape == (75,)
    np.testing.assert_array_equal(tracks.frames, np.arange(25) * 10)
    np.testing.assert_array_equal(tracks.width, 0.5)
    assert not tracks.has_width.any()
    assert set(tracks.keys()) == {"frame", "agent_id", "x", "y", "width"} and "x" in tracks
    d = tracks.to_dict()
    np.testing.assert_array_equal(d["x"], tracks.x)
    with pytest.raises(KeyError):
        tracks["nope"]


def test_windows_protocol(tmp_path: Path) -> None:
    tracks = vn.read_tracks(write_walkers(tmp_path / "w.csv", width=True))
    wins = vn.windows(tracks)
    assert len(wins) == 6  # 25 frames, 20 per window, stride 1
    w = wins[0]
    assert set(w) == {"frames", "agent_ids", "positions", "widths"}
    assert w["frames"].dtype == np.int64 and w["frames"].shape == (20,)
    np.testing.assert_array_equal(w["agent_ids"], [0, 1, 2])
    assert w["positions"].shape == (3, 20, 2) and w["positions"].dtype == np.float64
    np.testing.assert_allclose(w["widths"], [0.3, 0.4, 0.5])
    np.testing.assert_allclose(w["positions"][1, 5], [2.0, 0.5])
    assert len(vn.windows(tracks, stride=4)) == 2
    assert vn.windows(tracks, t_obs=2, t_pred=26) == []
    # A dict of columns gives the same windows, and NaN widths take the default.
    d = tracks.to_dict()
    for a, b in zip(vn.windows(d), wins):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
    d["width"] = np.full(len(tracks), np.nan)
    np.testing.assert_array_equal(vn.windows(d, default_width=0.7)[0]["widths"], 0.7)


def test_eth_ucy_file(data_dir: Path) -> None:
    path = sorted((data_dir / "zara1" / "test").iterdir())[0]
    tracks = vn.read_tracks(path)
    assert tracks.frame_step == 10
    wins = vn.windows(tracks)
    assert wins and all(len(w["agent_ids"]) >= 2 for w in wins)


def test_evaluate_baselines(data_dir: Path) -> None:
    cv = vn.evaluate(data_dir, "zara1", model="cv")
    assert cv["fold"] == "zara1" and cv["split"] == "test"
    overall = cv["overall"]
    assert overall["file"] == "all" and overall["mse"] is None
    assert overall["windows"] == sum(f["windows"] for f in cv["files"])
    assert 0.0 < overall["ade"] < overall["fde"] < 5.0
    linear = vn.evaluate(str(data_dir), "zara1", model="linear", stride=10)
    assert linear["overall"]["windows"] < overall["windows"]


def test_evaluate_views(data_dir: Path, model: vn.Model) -> None:
    # Constant velocity is symmetric under the mirror and the turns: its view average is itself.
    cv = vn.evaluate(data_dir, "zara1", model="cv", split="val", stride=10)
    views = vn.evaluate(
        data_dir, "zara1", model="cv", split="val", stride=10, mirror=True, turn_standing=0.1
    )
    assert views["predictor"] == "constant velocity+mirror+turns<0.1m/s"
    assert abs(views["overall"]["ade"] - cv["overall"]["ade"]) < 1e-9
    assert abs(views["overall"]["fde"] - cv["overall"]["fde"]) < 1e-9
    # The network is not: each view changes its prediction. The built-in model predicts the
    # targets below its standing_speed (0.1 m/s) by constant velocity, so turning only those
    # changes nothing, and turning those below 0.3 m/s does.
    assert model.config["standing_speed"] == 0.1
    plain = model.evaluate(data_dir, "zara1", split="val", stride=40)
    mirrored = model.evaluate(data_dir, "zara1", split="val", stride=40, mirror=True)
    turned = model.evaluate(data_dir, "zara1", split="val", stride=40, turn_standing=0.3)
    still = model.evaluate(data_dir, "zara1", split="val", stride=40, turn_standing=0.1)
    reports = [r["overall"] for r in (plain, mirrored, turned)]
    assert len({r["targets"] for r in reports}) == 1
    assert len({r["ade"] for r in reports}) == 3
    assert abs(still["overall"]["ade"] - plain["overall"]["ade"]) < 1e-12
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="turn_standing"):
            vn.evaluate(data_dir, "zara1", model="cv", stride=50, turn_standing=bad)


def test_predict_views(model: vn.Model) -> None:
    # A walker, someone standing still (jitter of a centimetre) and a slow one (0.15 m/s).
    history = np.zeros((3, 8, 2))
    history[0, :, 0] = 0.4 * np.arange(8)
    history[1] = [3.0, 1.0]
    history[1, -1] += [0.01, 0.0]
    history[2] = [-2.0, 2.0]
    history[2, -1] += [0.0, 0.06]
    plain = model.predict(history)
    mirrored = model.predict(history, mirror=True)
    turned = model.predict(history, turn_standing=0.3)
    # The one standing still is below the built-in model's standing_speed: constant velocity.
    assert model.config["standing_speed"] == 0.1
    steps = np.arange(1, plain.shape[1] + 1)[:, None]
    np.testing.assert_allclose(plain[1], history[1, -1] + steps * [0.01, 0.0], rtol=0, atol=1e-12)
    # The mirror changes the walkers; the turns only the slow one (constant velocity turned and
    # turned back is itself).
    assert not np.allclose(plain[[0, 2]], mirrored[[0, 2]], atol=1e-6)
    np.testing.assert_allclose(mirrored[1], plain[1], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(turned[0], plain[0])
    np.testing.assert_allclose(turned[1], plain[1], rtol=0, atol=1e-12)
    assert not np.allclose(turned[2], plain[2], atol=1e-6)
    # By hand: the mirror's average is the mean of the scene's and the mirrored scene's.
    flip = np.array([1.0, -1.0])
    by_hand = 0.5 * (plain + model.predict(history * flip) * flip)
    np.testing.assert_allclose(mirrored, by_hand, atol=1e-9)
    with pytest.raises(ValueError, match="turn_standing"):
        model.predict(history, turn_standing=-0.1)


def test_evaluate_network_smoke(data_dir: Path, model: vn.Model) -> None:
    report = model.evaluate(data_dir, "zara1", stride=200)
    overall = report["overall"]
    assert overall["windows"] >= 1 and overall["mse"] is not None
    assert np.isfinite([overall["ade"], overall["fde"], overall["mse"]]).all()
    same = vn.evaluate(data_dir, "zara1", stride=200, threads=1)
    assert same["overall"] == overall


def test_text_agent_ids(tmp_path: Path) -> None:
    path = tmp_path / "named.csv"
    lines = ["frame,agent_id,x,y"]
    names = ["ped_1", "4f3c2a8e-1b9d-4c7e-9a0f-2d6b5e8c1a7f", "Biker_12"]
    for f in range(20):
        for k, name in enumerate(names):
            lines.append(f"{f * 10},{name},{0.4 * f},{k}")
    path.write_text("\n".join(lines) + "\n")
    tracks = vn.read_tracks(path)
    assert tracks.agent_id.dtype.kind == "U"
    assert sorted(set(tracks.agent_id)) == sorted(names)
    w = vn.windows(tracks)[0]
    assert list(w["agent_ids"]) == sorted(names)
    # Dicts of columns take str ids (a numpy array or a list) and give the same windows.
    d = tracks.to_dict()
    for ids in (d["agent_id"], list(d["agent_id"])):
        d2 = dict(d, agent_id=ids)
        assert list(vn.windows(d2)[0]["agent_ids"]) == sorted(names)
    # Integer ids stay int64; mixed ids come back as str.
    d3 = dict(d, agent_id=[7 if a == "ped_1" else a for a in d["agent_id"]])
    assert list(vn.windows(d3)[0]["agent_ids"]) == ["7", *sorted(names[1:])]
    with pytest.raises(ValueError, match="is not an id"):
        vn.windows(dict(d, agent_id=["a,b"] * len(d["x"])))
    with pytest.raises(ValueError, match="expected str or int ids"):
        vn.windows(dict(d, agent_id=[1.5] * len(d["x"])))


def test_read_tracks_resamples_like_the_cli(tmp_path: Path) -> None:
    # 10 Hz rows of straight walkers, frame ids counting 10 Hz frames.
    path = tmp_path / "fast.csv"
    lines = ["frame,agent_id,x,y"]
    for f in range(81):
        for a in range(2):
            lines.append(f"{f},{a},{0.1 * f},{a + 0.05 * f}")
    path.write_text("\n".join(lines) + "\n")
    raw = vn.read_tracks(path)
    assert raw.resampling is None and raw.frame_step == 1
    tracks = vn.read_tracks(path, fps=10)
    assert "every 4th frame" in tracks.resampling
    np.testing.assert_array_equal(tracks.frames, np.arange(0, 81, 4))
    np.testing.assert_allclose(tracks.x[::2], 0.4 * np.arange(21))
    odd = vn.read_tracks(path, fps=12)
    assert "interpolated" in odd.resampling
    assert odd.frames[-1] == 80
    with pytest.raises(ValueError, match="more than the model's step"):
        vn.read_tracks(path, fps=1)
    with pytest.raises(ValueError, match="fps"):
        vn.read_tracks(path, fps=0)


def test_evaluate_warns_when_the_model_saw_the_scene(data_dir: Path) -> None:
    with pytest.warns(UserWarning, match="trained on part of biwi_eth"):
        vn.evaluate(fold="eth", stride=50)
    fold_model = vn.Model(WEIGHTS / "visionnet-compact-eth.safetensors")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fold_model.evaluate(fold="eth", stride=50)
        vn.evaluate(fold="eth", model="cv", stride=50)


def test_evaluate_defaults_to_the_shipped_data(data_dir: Path) -> None:
    report = vn.evaluate(fold="zara1", model="cv")["overall"]
    assert report["targets"] == 2253
    assert round(report["ade"], 3) == 0.431 and round(report["fde"], 3) == 0.960
    with pytest.raises(ValueError, match="fold: required"):
        vn.evaluate(model="cv")
