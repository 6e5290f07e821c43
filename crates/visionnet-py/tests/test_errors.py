"""Bad arguments raise ValueError (saying what was expected), missing files OSError."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import visionnet_py as vn
from conftest import straight_scene


@pytest.fixture()
def history() -> np.ndarray:
    return straight_scene(3)


def test_wrong_dtype(model: vn.Model, history: np.ndarray) -> None:
    expected = "history: expected a float array of shape [N, 8, 2], got dtype int64"
    with pytest.raises(ValueError, match=re.escape(expected)):
        model.predict(history.astype(np.int64))


def test_wrong_shape(model: vn.Model, history: np.ndarray) -> None:
    expected = "history: expected a float array of shape [N, 8, 2], got shape (3, 7, 2)"
    with pytest.raises(ValueError, match=re.escape(expected)):
        model.predict(history[:, :7].copy())
    with pytest.raises(ValueError, match=re.escape("got shape (8, 2)")):
        model.predict(history[0].copy())


def test_not_an_array(model: vn.Model, history: np.ndarray) -> None:
    with pytest.raises(ValueError, match="history: expected a numpy float array .* got list"):
        model.predict(history.tolist())


def test_nan(model: vn.Model, history: np.ndarray) -> None:
    history[1, 4, 0] = np.nan
    expected = "history: contains NaN or infinity (at index (1, 4, 0))"
    with pytest.raises(ValueError, match=re.escape(expected)):
        model.predict(history)
    history[1, 4, 0] = np.inf
    with pytest.raises(ValueError, match="NaN or infinity"):
        vn.rasterize(history)


def test_any_layout_is_accepted(model: vn.Model) -> None:
    # Strided views, Fortran order and negative strides predict as their contiguous copies.
    long = straight_scene(6, t_future=12)
    views = {
        "every other agent": straight_scene(6)[::2],
        "the first 8 steps": long[:, :8],
        "Fortran order": np.asfortranarray(straight_scene(3)),
        "reversed agents": straight_scene(4)[::-1],
        "float32 view": long.astype(np.float32)[:, :8],
    }
    for name, view in views.items():
        assert not view.flags.c_contiguous or name == "float32 view", name
        expected = model.predict(np.ascontiguousarray(view))
        np.testing.assert_array_equal(model.predict(view), expected, err_msg=name)
    out = model.forward(views["Fortran order"])
    np.testing.assert_array_equal(
        out["logits"], model.forward(np.ascontiguousarray(views["Fortran order"]))["logits"]
    )


def test_coordinates_beyond_the_cli_bound(model: vn.Model) -> None:
    history = straight_scene(3)
    history[2, 5, 1] = 1e30
    expected = "history: 1000000000000000000000000000000 at index (2, 5, 1) is out of range"
    with pytest.raises(ValueError, match=re.escape(expected)):
        model.predict(history)
    with pytest.raises(ValueError, match="out of range"):
        vn.rasterize(history)
    history[2, 5, 1] = 9.9e6  # within the bound, as in the CLI
    assert model.predict(history).shape == (3, 12, 2)


def test_empty(model: vn.Model) -> None:
    with pytest.raises(ValueError, match=re.escape("with N >= 1, got shape (0, 8, 2)")):
        model.predict(np.zeros((0, 8, 2)))


def test_widths_and_future(model: vn.Model, history: np.ndarray) -> None:
    expected = "widths: expected a float array of shape [3]"
    with pytest.raises(ValueError, match=re.escape(expected)):
        model.predict(history, widths=np.ones(2))
    with pytest.raises(ValueError, match="widths: expected positive widths"):
        model.predict(history, widths=np.array([0.5, -1.0, 0.5]))
    expected = "future: expected a float array of shape [3, 12, 2]"
    with pytest.raises(ValueError, match=re.escape(expected)):
        model.loss(history, np.zeros((2, 12, 2)))


def test_forward_inputs_checks(model: vn.Model, history: np.ndarray) -> None:
    r = vn.rasterize(history)
    args = [r[k] for k in ("ogm", "features", "basic_dis", "noise_dis", "pair_target", "self_pair")]
    bad = list(args)
    bad[4] = args[4].astype(np.float32)
    with pytest.raises(ValueError, match="pair_target: expected an int64 array"):
        model.forward_inputs(*bad)
    bad[4] = -args[4] - 1
    with pytest.raises(ValueError, match="pair_target: expected non-negative indices"):
        model.forward_inputs(*bad)
    bad = list(args)
    bad[0] = args[0][:, :, :32].copy()
    expected = "ogm: expected a float array of shape [N, 8, 64, 64]"
    with pytest.raises(ValueError, match=re.escape(expected)):
        model.forward_inputs(*bad)
    bad = list(args)
    bad[5] = args[5][:2].copy()
    with pytest.raises(ValueError, match="ogm"):
        model.forward_inputs(*bad)


def test_decode_checks() -> None:
    logits = np.zeros((2, 12, 64, 64), np.float32)
    expected = "origin: expected a float array of shape [2, 2]"
    with pytest.raises(ValueError, match=re.escape(expected)):
        vn.decode(logits, np.zeros((3, 2)), np.zeros(2))
    with pytest.raises(ValueError, match="advance: must be zero"):
        vn.decode(logits, np.zeros((2, 2)), np.zeros(2), advance=np.ones((2, 2)))
    wrong_shape = "advance: expected a float array of shape [2, 2]"
    with pytest.raises(ValueError, match=re.escape(wrong_shape)):
        vn.decode(logits, np.zeros((2, 2)), np.zeros(2), advance=np.zeros(2))
    cv = {"future_frame": "constant_velocity"}
    with pytest.raises(ValueError, match="advance: required"):
        vn.decode(logits, np.zeros((2, 2)), np.zeros(2), config=cv)
    nan = "advance: contains NaN or infinity (at index (0, 0))"
    with pytest.raises(ValueError, match=re.escape(nan)):
        vn.decode(logits, np.zeros((2, 2)), np.zeros(2), config=cv, advance=np.full((2, 2), np.nan))


def test_missing_files(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="nope.safetensors"):
        vn.Model(tmp_path / "nope.safetensors")
    with pytest.raises(OSError, match="nope.csv"):
        vn.read_tracks(tmp_path / "nope.csv")
    with pytest.raises(OSError):
        vn.evaluate(tmp_path, "zara1", model="cv")


def test_bad_files(tmp_path: Path) -> None:
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        vn.Model(junk)
    tracks = tmp_path / "bad.csv"
    tracks.write_text("frame,agent_id,x,y\n0,1,0.0,0.0\n10,1,abc,0.0\n")
    with pytest.raises(ValueError, match=re.escape("bad.csv:3: x: `abc` is not a number")):
        vn.read_tracks(tracks)


def test_bad_options(history: np.ndarray) -> None:
    with pytest.raises(ValueError, match="threads"):
        vn.Model(threads=0)
    with pytest.raises(ValueError, match="bogus"):
        vn.rasterize(history, config={"bogus": 1})
    with pytest.raises(ValueError, match="unknown preset"):
        vn.rasterize(history, config="huge")
    with pytest.raises(ValueError, match="model: expected"):
        vn.evaluate(".", "zara1", model="transformer")
    with pytest.raises(ValueError, match="t_pred"):
        vn.windows(
            {
                "frame": np.zeros(1, np.int64),
                "agent_id": np.zeros(1, np.int64),
                "x": np.zeros(1),
                "y": np.zeros(1),
            },
            t_obs=8,
            t_pred=8,
        )
    with pytest.raises(ValueError, match="tracks: expected a Tracks"):
        vn.windows([1, 2, 3])
    with pytest.raises(ValueError, match="`x` is missing"):
        vn.windows({"frame": np.zeros(1, np.int64), "agent_id": np.zeros(1, np.int64)})
