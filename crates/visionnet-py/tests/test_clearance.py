"""The predictions of one scene kept apart (config `clearance`, format_version 7, and
`clearance_holds_standing`, 8): the engine's rule from Python (`keep_apart`) on hand-made
paths, held targets included, TrajNet++'s collisions (`collisions`) as `visionnet eval` counts
them, a file with the keys predicting what the rule makes of the same file's predictions
without them (mode 1 too), and the selector of the reference
(`training/visionnet_ref/clearance.py`). Torch-free."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import visionnet_py as vn
from conftest import HOTEL_SLICE, REPO, as_older_file, straight_scene

sys.path.insert(0, str(REPO / "training"))
from visionnet_ref import clearance as cl  # noqa: E402
from visionnet_ref import cv_blend, decode_window, standing  # noqa: E402
from visionnet_ref.weights_file import read_header  # noqa: E402


def side_by_side(gap: float) -> np.ndarray:
    """Two walkers `gap` metres apart across their common heading along x, 12 steps."""
    x = 0.5 * np.arange(1, 13, dtype=np.float64)
    return np.stack([np.stack([x, np.zeros(12)], -1), np.stack([x, np.full(12, gap)], -1)])


def test_keep_apart_pushes_both_half_way_and_leaves_distant_paths() -> None:
    near = side_by_side(0.1)
    kept = vn.keep_apart(near, 0.4)
    np.testing.assert_allclose(np.linalg.norm(kept[0] - kept[1], axis=-1), 0.4, rtol=0, atol=1e-12)
    np.testing.assert_allclose(kept.mean(axis=0), near.mean(axis=0), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(near, side_by_side(0.1))  # a new array; the input is kept
    far = side_by_side(0.5)
    np.testing.assert_array_equal(vn.keep_apart(far, 0.4), far)
    for bad in (0.0, -0.4, float("nan")):
        with pytest.raises(ValueError, match="clearance"):
            vn.keep_apart(near, bad)
    with pytest.raises(ValueError, match="positions"):
        vn.keep_apart(np.zeros((2, 12, 3)), 0.4)


def test_a_held_target_stays_and_the_other_makes_the_whole_room() -> None:
    near = side_by_side(0.1)
    kept = vn.keep_apart(near, 0.4, held=np.array([True, False]))
    np.testing.assert_array_equal(kept[0], near[0])
    np.testing.assert_allclose(kept[1, :, 1], 0.4, rtol=0, atol=1e-12)
    alike = vn.keep_apart(near, 0.4)
    np.testing.assert_array_equal(vn.keep_apart(near, 0.4, held=[True, True]), alike)
    np.testing.assert_array_equal(vn.keep_apart(near, 0.4, held=[False, False]), alike)
    with pytest.raises(ValueError, match="held: 3 values for 2 targets"):
        vn.keep_apart(near, 0.4, held=[True, False, False])


def test_collisions_read_predictions_for_col_i_and_truths_for_col_ii() -> None:
    # Predictions: A and B 0.19 m apart (they collide), C 3 m off. Truths: B far away, C
    # through A's prediction and A's through C's, so that C collides only with a true path.
    pred = np.concatenate([side_by_side(0.19), side_by_side(0.0)[:1] + [0.0, 3.0]])
    truth = pred.copy()
    truth[0] = pred[2] + [0.0, 0.1]
    truth[1] = pred[1] + [0.0, -5.0]
    truth[2] = pred[0] + [0.0, 0.05]
    col_pred, col_gt = vn.collisions(pred, truth)
    assert col_pred.tolist() == [True, True, False]
    assert col_gt.tolist() == [True, True, True]
    col_pred, _ = vn.collisions(side_by_side(0.21), side_by_side(0.21))
    assert col_pred.tolist() == [False, False]
    with pytest.raises(ValueError, match="gt"):
        vn.collisions(pred, truth[:2])


def test_a_file_with_a_clearance_predicts_its_predictions_kept_apart(hotel_copy) -> None:
    scene = straight_scene(6, seed=2)
    # Agents 0 and 1 walk side by side, 0.15 m apart.
    scene[1] = scene[0] + [0.1, 0.11]
    as_older_file(hotel_copy, 6, "cv_blend_crowd", "cv_blend_radius", "clearance")
    model = vn.Model(hotel_copy, threads=1)
    assert model.config["clearance"] is None
    plain = model.predict(scene)
    cl.set_clearance(hotel_copy, 0.5, {"chosen": 0.5})
    meta = read_header(hotel_copy)[0]["__metadata__"]
    assert meta["format_version"] == "7"
    model = vn.Model(hotel_copy, threads=1)
    assert model.config["clearance"] == 0.5
    got = model.predict(scene)
    np.testing.assert_allclose(got, vn.keep_apart(plain, 0.5), rtol=0, atol=1e-12)
    assert np.abs(got - plain).max() > 1e-3
    assert not vn.collisions(got, got)[0].any()
    # Mode 1 is the prediction.
    positions, _ = model.predict(scene, modes=3)
    np.testing.assert_allclose(positions[:, 0], got, rtol=0, atol=1e-12)
    # With the standing targets held: agent 2 stands (0.01 m a step, under the file's 0.3 m/s)
    # beside agent 0's path; the file predicts the rule with those targets held.
    scene[2] = scene[0, -1] + [0.0, 0.12] + 0.01 * np.arange(8)[:, None] * [1.0, 0.0]
    still = np.linalg.norm(scene[:, -1] - scene[:, -2], axis=-1) < 0.3 * model.config["dt"]
    assert still.tolist() == [False, False, True, False, False, False]
    cl.set_clearance(hotel_copy, None, {})
    plain = vn.Model(hotel_copy, threads=1).predict(scene)
    cl.set_clearance(hotel_copy, 0.5, {"chosen": 0.5}, hold=True)
    assert read_header(hotel_copy)[0]["__metadata__"]["format_version"] == "8"
    model = vn.Model(hotel_copy, threads=1)
    assert model.config["clearance_holds_standing"] is True
    got = model.predict(scene)
    np.testing.assert_allclose(got, vn.keep_apart(plain, 0.5, held=still), rtol=0, atol=1e-12)
    assert np.abs(got - vn.keep_apart(plain, 0.5)).max() > 1e-3
    positions, _ = model.predict(scene, modes=3)
    np.testing.assert_allclose(positions[:, 0], got, rtol=0, atol=1e-12)
    # Removing the key restores the file's predictions.
    cl.set_clearance(hotel_copy, None, {})
    np.testing.assert_array_equal(vn.Model(hotel_copy, threads=1).predict(scene), plain)
    with pytest.raises(ValueError, match=r"clearance = -0.1"):
        cl.set_clearance(hotel_copy, -0.1, {})


def test_the_selector_scores_what_the_evaluator_scores(hotel_copy) -> None:
    files = sorted((HOTEL_SLICE / "hotel" / "test").iterdir())
    as_older_file(hotel_copy, 6, "cv_blend_crowd", "cv_blend_radius", "clearance")
    windows = cl.collect(hotel_copy, files, stride=20, threads=1)
    assert any(standing.any() for _, _, standing in windows)
    for c, hold in ((None, False), (0.45, False), (0.45, True), (1.5, False), (1.5, True)):
        if c is not None:
            cl.set_clearance(hotel_copy, c, {"chosen": c}, hold=hold)
        r = vn.evaluate(
            HOTEL_SLICE, "hotel", weights=hotel_copy, split="test", stride=20, threads=1
        )
        s = cl.scores(windows, c, hold)
        assert sum(len(p) for p, _, _ in windows) == r["overall"]["targets"] > 0
        for key in ("ade", "fde", "col_pred", "col_gt"):
            assert s[key] == pytest.approx(r["overall"][key], rel=1e-9), (key, hold)
    # A wide clearance moves a standing target of the slice unless it is held.
    assert cl.scores(windows, 1.5, True)["ade"] != cl.scores(windows, 1.5, False)["ade"]
    table = {None: {"ade": 1.0}, 0.25: {"ade": 1.001}, 0.3: {"ade": 1.002}, 0.35: {"ade": 1.004}}
    assert cl.choose(table, 0.0025) == 0.3
    assert cl.choose(table, 0.0005) is None


def test_the_other_selectors_read_a_file_whose_clearance_holds_standing_targets(hotel_copy) -> None:
    """The selectors decode without the settings applied after decoding, so a version 8 file
    scores as the same file without its clearance; and a file whose standing speed is removed
    holds no one."""
    files = sorted((HOTEL_SLICE / "hotel" / "test").iterdir())
    before = (
        cv_blend.collect(hotel_copy, files, 20, 1),
        standing.score_speeds(hotel_copy, files, (None, 0.1), 20, 1),
        decode_window.score_windows(hotel_copy, files, (5, 7), 20, 1),
    )
    cl.set_clearance(hotel_copy, 0.4, {"chosen": 0.4}, hold=True)
    after = (
        cv_blend.collect(hotel_copy, files, 20, 1),
        standing.score_speeds(hotel_copy, files, (None, 0.1), 20, 1),
        decode_window.score_windows(hotel_copy, files, (5, 7), 20, 1),
    )
    for a, b in zip(before[0], after[0]):
        np.testing.assert_array_equal(a, b)
    assert before[1:] == after[1:]
    standing.set_standing_speed(hotel_copy, None, {})
    config = vn.Model(hotel_copy, threads=1).config
    assert config["standing_speed"] is None and config["clearance_holds_standing"] is False
