"""People standing still predicted by constant velocity (config `standing_speed`, format_version
5): the selector of the reference (`training/visionnet_ref/standing.py`) scores what the
engine's evaluator scores, the engine replaces exactly the standing targets, and a file
without the key decodes as before. Torch-free."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
import visionnet_py as vn
from conftest import HOTEL_SLICE, REPO, as_older_file, straight_scene

sys.path.insert(0, str(REPO / "training"))
from visionnet_ref import standing as st  # noqa: E402
from visionnet_ref.weights_file import read_header  # noqa: E402


def test_scores_match_the_engine_evaluator(hotel_copy) -> None:
    files = sorted((HOTEL_SLICE / "hotel" / "test").iterdir())
    scores = st.score_speeds(hotel_copy, files, (None, 0.1, 0.3), stride=20, threads=1)
    for speed, (ade, fde, n, _) in scores.items():
        st.set_standing_speed(hotel_copy, speed, {"chosen": speed})
        assert vn.Model(hotel_copy, threads=1).config["standing_speed"] == speed
        r = vn.evaluate(
            HOTEL_SLICE, "hotel", weights=hotel_copy, split="test", stride=20, threads=1
        )
        assert n == r["overall"]["targets"] > 0
        assert ade == pytest.approx(r["overall"]["ade"], rel=1e-9)
        assert fde == pytest.approx(r["overall"]["fde"], rel=1e-9)
    # The slice has people standing still, and replacing them changes the score.
    assert scores[0.1][3] > 0
    assert scores[0.1][0] != scores[None][0]


def test_only_the_standing_targets_take_constant_velocity(hotel_copy) -> None:
    scene = straight_scene(4, seed=5)
    # Agent 0 stands still with a 1 cm jitter on its last step; agent 1 walks at 0.2 m/s.
    scene[0] = scene[0, :1]
    scene[0, -1] += [0.01, 0.0]
    scene[1] = scene[1, :1] + np.arange(8)[:, None] * [0.08, 0.0]
    st.set_standing_speed(hotel_copy, None, {})
    plain = vn.Model(hotel_copy, threads=1)
    decoded = plain.predict(scene)
    st.set_standing_speed(hotel_copy, 0.1, {"chosen": 0.1})
    model = vn.Model(hotel_copy, threads=1)
    got = model.predict(scene)
    cv = st.constant_velocity(scene, got.shape[1])
    np.testing.assert_allclose(got[0], cv[0], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(got[1:], decoded[1:])
    assert np.abs(decoded[0] - cv[0]).max() > 1e-3
    # The same rule in the selector.
    np.testing.assert_allclose(st.with_standing(decoded, scene, 0.1, 0.4), got, rtol=0, atol=1e-12)
    # Mode 1 is the prediction, the standing target's included.
    positions, probabilities = model.predict(scene, modes=3)
    np.testing.assert_allclose(positions[:, 0], got, rtol=0, atol=1e-12)
    assert probabilities.shape == (4, 3)


def test_format_version_and_bad_speeds(hotel_copy) -> None:
    # The copy made a version 4 file (without the keys of versions 5 to 7).
    as_older_file(hotel_copy, 4, "cv_blend", "cv_blend_crowd", "cv_blend_radius", "clearance")
    st.set_standing_speed(hotel_copy, None, {})
    meta = read_header(hotel_copy)[0]["__metadata__"]
    assert meta["format_version"] == "4"
    assert "standing_speed" not in json.loads(meta["config"])
    assert vn.Model(hotel_copy, threads=1).config["standing_speed"] is None
    st.set_standing_speed(hotel_copy, 0.1, {"chosen": 0.1}, val=(0.25, 0.5))
    meta = read_header(hotel_copy)[0]["__metadata__"]
    assert meta["format_version"] == "5"
    assert json.loads(meta["config"])["standing_speed"] == 0.1
    training = vn.Model(hotel_copy, threads=1).training
    assert (training["val_ade"], training["val_fde"]) == (0.25, 0.5)
    for bad in (0.0, -0.1, float("nan")):
        with pytest.raises(ValueError, match="standing_speed"):
            st.set_standing_speed(hotel_copy, bad, {})
    assert st.parse_candidates("0.1,none,0.2") == (None, 0.1, 0.2)
    with pytest.raises(ValueError, match="positive"):
        st.parse_candidates("0.1,-1")
