"""The decoded positions mixed with constant velocity step by step (config `cv_blend`,
format_version 6): the selector of the reference (`training/visionnet_ref/cv_blend.py`) scores
what the engine's evaluator scores, the engine mixes by exactly the rule the selector assumes
(after the standing targets), and a file without the key decodes as before. Torch-free."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
import visionnet_py as vn
from conftest import HOTEL_SLICE, REPO, as_older_file, straight_scene

sys.path.insert(0, str(REPO / "training"))
from visionnet_ref import cv_blend as cb  # noqa: E402
from visionnet_ref import standing as st  # noqa: E402
from visionnet_ref.weights_file import read_header  # noqa: E402

WEIGHTS = [0.0, 0.25, 0.5, 0.6, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95, 1.0, 1.0]


def test_scores_match_the_engine_evaluator(hotel_copy) -> None:
    files = sorted((HOTEL_SLICE / "hotel" / "test").iterdir())
    cb.set_cv_blend(hotel_copy, None, {})
    decoded, cv, truth = cb.collect(hotel_copy, files, stride=20, threads=1)
    chosen, errors = cb.choose(decoded, cv, truth)
    assert errors.shape == (len(cb.GRID), 12)
    # Each step's weight is that step's lowest error on the grid.
    for t, w in enumerate(chosen):
        assert errors[cb.GRID.index(w), t] == errors[:, t].min()
    for weights in (None, WEIGHTS, chosen):
        cb.set_cv_blend(hotel_copy, weights, {"chosen": weights})
        assert vn.Model(hotel_copy, threads=1).config["cv_blend"] == weights
        r = vn.evaluate(
            HOTEL_SLICE, "hotel", weights=hotel_copy, split="test", stride=20, threads=1
        )
        ade, fde = cb.scores(decoded, cv, truth, weights)
        assert decoded.shape[0] == r["overall"]["targets"] > 0
        assert ade == pytest.approx(r["overall"]["ade"], rel=1e-9)
        assert fde == pytest.approx(r["overall"]["fde"], rel=1e-9)
    # The mix chosen on these windows is no worse on them than either alone.
    assert cb.scores(decoded, cv, truth, chosen)[0] <= min(
        cb.scores(decoded, cv, truth, None)[0], cb.scores(cv, cv, truth, None)[0]
    )


def test_the_engine_mixes_after_the_standing_targets(hotel_copy) -> None:
    scene = straight_scene(4, seed=5)
    # Agent 0 stands still with a 1 cm jitter on its last step; the others walk.
    scene[0] = scene[0, :1]
    scene[0, -1] += [0.01, 0.0]
    st.set_standing_speed(hotel_copy, 0.1, {})
    cb.set_cv_blend(hotel_copy, None, {})
    unmixed = vn.Model(hotel_copy, threads=1).predict(scene)
    cb.set_cv_blend(hotel_copy, WEIGHTS, {"chosen": WEIGHTS})
    model = vn.Model(hotel_copy, threads=1)
    got = model.predict(scene)
    cv = st.constant_velocity(scene, 12)
    np.testing.assert_allclose(got, cb.blend(unmixed, scene, WEIGHTS), rtol=0, atol=1e-12)
    # Step 1 is constant velocity (weight 0), the last steps the maps (weight 1).
    np.testing.assert_allclose(got[:, 0], cv[:, 0], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(got[:, -2:], unmixed[:, -2:])
    np.testing.assert_allclose(got[0], cv[0], rtol=0, atol=1e-12)
    assert np.abs(got[1:, 1:10] - unmixed[1:, 1:10]).max() > 1e-4
    # Mode 1 is the prediction.
    positions, probabilities = model.predict(scene, modes=3)
    np.testing.assert_allclose(positions[:, 0], got, rtol=0, atol=1e-12)
    assert probabilities.shape == (4, 3)


def test_format_version_and_bad_weights(hotel_copy) -> None:
    # The copy made a version 5 file (without the keys of versions 6 and 7).
    as_older_file(hotel_copy, 5, "cv_blend", "cv_blend_crowd", "cv_blend_radius", "clearance")
    cb.set_cv_blend(hotel_copy, None, {})
    assert read_header(hotel_copy)[0]["__metadata__"]["format_version"] == "5"
    meta = read_header(hotel_copy)[0]["__metadata__"]
    assert "cv_blend" not in json.loads(meta["config"])
    assert vn.Model(hotel_copy, threads=1).config["cv_blend"] is None
    cb.set_cv_blend(hotel_copy, WEIGHTS, {"chosen": WEIGHTS}, val=(0.25, 0.5))
    meta = read_header(hotel_copy)[0]["__metadata__"]
    assert meta["format_version"] == "6"
    assert json.loads(meta["config"])["cv_blend"] == WEIGHTS
    training = vn.Model(hotel_copy, threads=1).training
    assert (training["val_ade"], training["val_fde"]) == (0.25, 0.5)
    with pytest.raises(ValueError, match=r"cv_blend\[1\] = 1.5"):
        cb.set_cv_blend(hotel_copy, [0.0, 1.5] + [1.0] * 10, {})
    with pytest.raises(ValueError, match="11 weights"):
        cb.set_cv_blend(hotel_copy, [1.0] * 11, {})
    with pytest.raises(ValueError, match="11 weights"):
        cb.blend(np.zeros((1, 12, 2)), np.zeros((1, 8, 2)), [1.0] * 11)


CROWD = [[0.5] * 12, [0.25] * 12, [0.0] + [0.1] * 11]


def test_the_engine_mixes_each_crowd_by_its_row(hotel_copy) -> None:
    # Five walkers; agents 0, 1 and 2 end 1 m apart in a line, 3 and 4 far from everyone.
    scene = straight_scene(5, seed=3)
    ends = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [20.0, 0.0], [0.0, 30.0]])
    scene = scene - scene[:, -1:] + ends[:, None]
    assert list(cb.neighbours(scene, 1.5)) == [1, 2, 1, 0, 0]
    assert list(cb.neighbours(scene, 2.5)) == [2, 2, 2, 0, 0]
    cb.set_cv_blend(hotel_copy, None, {})
    unmixed = vn.Model(hotel_copy, threads=1).predict(scene)
    cv = st.constant_velocity(scene, 12)
    for radius in (1.5, 2.5):
        cb.set_cv_blend(hotel_copy, WEIGHTS, {}, crowd=CROWD, radius=radius)
        got = vn.Model(hotel_copy, threads=1).predict(scene)
        want = cb.blend(unmixed, scene, WEIGHTS, CROWD, radius)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
        # Row by row, from the rule itself: a target with k near takes row min(k, 3) - 1.
        for i, k in enumerate(cb.neighbours(scene, radius)):
            w = np.asarray(WEIGHTS if k == 0 else CROWD[min(k, 3) - 1])[:, None]
            np.testing.assert_allclose(got[i], w * unmixed[i] + (1 - w) * cv[i], rtol=0, atol=1e-12)
    meta = read_header(hotel_copy)[0]["__metadata__"]
    assert meta["format_version"] == "9"
    config = vn.Model(hotel_copy, threads=1).config
    assert (config["cv_blend_crowd"], config["cv_blend_radius"]) == (CROWD, 2.5)
    # Without the rows every target is mixed by `cv_blend` alone, and the keys go.
    cb.set_cv_blend(hotel_copy, WEIGHTS, {})
    config = vn.Model(hotel_copy, threads=1).config
    assert (config["cv_blend_crowd"], config["cv_blend_radius"]) == (None, None)
    with pytest.raises(ValueError, match="only with cv_blend"):
        cb.set_cv_blend(hotel_copy, None, {}, crowd=CROWD, radius=1.5)
    with pytest.raises(ValueError, match="cv_blend_radius = None"):
        cb.set_cv_blend(hotel_copy, WEIGHTS, {}, crowd=CROWD)
    with pytest.raises(ValueError, match=r"cv_blend_crowd\[2\]\[0\] = -0.5"):
        cb.set_cv_blend(hotel_copy, WEIGHTS, {}, crowd=CROWD[:2] + [[-0.5] * 12], radius=1.5)


def test_crowd_scores_match_the_engine_evaluator(hotel_copy) -> None:
    files = sorted((HOTEL_SLICE / "hotel" / "test").iterdir())
    cb.set_cv_blend(hotel_copy, None, {})
    decoded, cv, truth, near = cb.collect_near(hotel_copy, files, stride=20, threads=1, radius=2.0)
    assert near.max() > 0
    weights, crowd, counts = cb.choose_crowd(decoded, cv, truth, near, 2)
    assert len(crowd) == 2 and sum(counts) == decoded.shape[0]
    cb.set_cv_blend(hotel_copy, weights, {}, crowd=crowd, radius=2.0)
    r = vn.evaluate(HOTEL_SLICE, "hotel", weights=hotel_copy, split="test", stride=20, threads=1)
    ade, fde = cb.scores_crowd(decoded, cv, truth, near, weights, crowd)
    assert ade == pytest.approx(r["overall"]["ade"], rel=1e-9)
    assert fde == pytest.approx(r["overall"]["fde"], rel=1e-9)
    # Per crowd the rows are chosen on their own targets: no worse there than one row for all.
    flat, _ = cb.choose(decoded, cv, truth)
    assert ade <= cb.scores(decoded, cv, truth, flat)[0] + 1e-12
