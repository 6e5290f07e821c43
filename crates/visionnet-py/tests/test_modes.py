"""Model.predict(modes=K) and the metrics of several futures in evaluate / Model.evaluate."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import visionnet_py as vn
from conftest import REPO, straight_scene


def test_predict_modes_shapes_probabilities_and_mode_1(model: vn.Model) -> None:
    history = straight_scene(5, seed=4)
    positions, probabilities = model.predict(history, modes=6)
    assert positions.shape == (5, 6, 12, 2) and positions.dtype == np.float64
    assert probabilities.shape == (5, 6) and probabilities.dtype == np.float64
    np.testing.assert_allclose(probabilities.sum(axis=1), 1.0, atol=1e-9)
    assert (probabilities >= 0).all()
    # Modes after the first by probability; mode 1 is the single prediction to the bit.
    assert (np.diff(probabilities[:, 1:], axis=1) <= 0).all()
    np.testing.assert_array_equal(positions[:, 0], model.predict(history))
    assert np.isfinite(positions).all()
    one, p1 = model.predict(history, modes=1)
    assert one.shape == (5, 1, 12, 2)
    np.testing.assert_array_equal(one[:, 0], model.predict(history))
    np.testing.assert_array_equal(p1, 1.0)


def test_predict_modes_bad_arguments(model: vn.Model) -> None:
    history = straight_scene(2)
    with pytest.raises(ValueError, match="modes"):
        model.predict(history, modes=0)
    with pytest.raises(ValueError, match="mirror"):
        model.predict(history, modes=3, mirror=True)
    with pytest.raises(OverflowError):
        model.predict(history, modes=-1)


def test_evaluate_reports_the_new_keys(data_dir: Path) -> None:
    keys = {"modes", "min_ade", "min_fde", "nll", "nll_outside", "col_pred", "col_gt"}
    cv = vn.evaluate(data_dir, "zara1", model="cv", stride=20, modes=20)["overall"]
    assert keys <= set(cv)
    assert cv["modes"] == 20 and cv["nll"] is None
    assert cv["min_ade"] == pytest.approx(cv["ade"]) and cv["min_fde"] == pytest.approx(cv["fde"])
    assert 0.0 <= cv["col_pred"] <= 1.0 and 0.0 <= cv["col_gt"] <= 1.0
    # The fold's own model, which never saw zara1.
    model = vn.Model(REPO / "weights" / "visionnet-compact-zara1.safetensors", threads=2)
    one = model.evaluate(data_dir, "zara1", stride=80)["overall"]
    many = model.evaluate(data_dir, "zara1", stride=80, modes=5)["overall"]
    assert one["ade"] == many["ade"] and one["col_pred"] == many["col_pred"]
    assert one["min_ade"] == pytest.approx(one["ade"])
    assert many["min_ade"] <= one["min_ade"] and many["min_fde"] <= one["min_fde"]
    assert np.isfinite(many["nll"]) and many["nll"] == one["nll"]
    with pytest.raises(ValueError, match="modes"):
        model.evaluate(data_dir, "zara1", stride=80, modes=0)
    with pytest.raises(ValueError, match="mirror"):
        vn.evaluate(data_dir, "zara1", stride=80, modes=2, mirror=True)
