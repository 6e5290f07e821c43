"""Model: predict, forward, loss, and the module functions that share its pipeline."""

from __future__ import annotations

import numpy as np
import pytest
import visionnet_py as vn
from conftest import REPO, straight_scene


def test_version_and_metadata(model: vn.Model) -> None:
    assert isinstance(vn.__version__, str) and vn.__version__.count(".") == 2
    cfg = model.config
    assert (cfg["t_obs"], cfg["t_pred"], cfg["grid"]) == (8, 20, 64)
    assert cfg["preset"] == "compact"
    assert set(model.parameter_counts) == {"interaction", "prediction"}
    assert all(v > 0 for v in model.parameter_counts.values())
    assert isinstance(model.training, dict)
    assert model.threads == 2 and model.format_version >= 1
    assert "compact" in repr(model)


def test_predict_shape_and_finite(model: vn.Model) -> None:
    history = straight_scene(5)
    out = model.predict(history)
    assert out.shape == (5, 12, 2) and out.dtype == np.float64
    assert np.isfinite(out).all()
    # The grid spans 16 m: a prediction is never further than that from the last position.
    assert (np.linalg.norm(out - history[:, -1:, :], axis=2) < 16.0).all()


def test_predict_float32_and_widths(model: vn.Model) -> None:
    history = straight_scene(3, seed=1)
    base = model.predict(history)
    f32 = model.predict(history.astype(np.float32))
    assert np.abs(f32 - base).max() < 0.05
    same = model.predict(history, widths=np.full(3, model.config["width"]))
    np.testing.assert_array_equal(same, base)
    assert model.predict(history, widths=0.5).shape == (3, 12, 2)


def test_weights_path_equals_builtin(model: vn.Model) -> None:
    other = vn.Model(REPO / "weights" / "visionnet-compact.safetensors", threads=1)
    history = straight_scene(4, seed=2)
    np.testing.assert_array_equal(other.predict(history), model.predict(history))


def test_forward_keys_and_decode(model: vn.Model) -> None:
    history = straight_scene(4, seed=3)
    out = model.forward(history)
    n, t, g = 4, 12, 64
    for key in ("ogm", "logits", "gdas", "mask"):
        assert out[key].shape == (n, t, g, g) and out[key].dtype == np.float32, key
    np.testing.assert_allclose(out["ogm"], 1.0 / (1.0 + np.exp(-out["logits"])), atol=1e-6)
    p = out["features"].shape[0]
    assert n <= p <= n * n
    assert out["input_ogm"].shape == (n, 8, g, g)
    assert out["basic_dis"].shape == out["noise_dis"].shape == (p, 8, g, g)
    assert out["pair_target"].dtype == np.int64 and out["self_pair"].shape == (n,)
    np.testing.assert_allclose(out["origin"], history[:, -1, :])
    assert out["heading"].shape == (n,)
    decoded = vn.decode(out["logits"], out["origin"], out["heading"])
    # `predict` mixes the decoded positions with constant velocity by the file's `cv_blend`
    # (no target of this scene stands still).
    w = np.asarray(model.config["cv_blend"])[None, :, None]
    step = history[:, -1] - history[:, -2]
    cv = history[:, -1:] + np.arange(1, t + 1)[None, :, None] * step[:, None, :]
    mixed = w * decoded + (1.0 - w) * cv
    # ...and then keeps the predictions the file's `clearance` apart.
    if model.config["clearance"] is not None:
        mixed = vn.keep_apart(mixed, model.config["clearance"])
    np.testing.assert_allclose(mixed, model.predict(history), rtol=0, atol=1e-12)
    again = model.forward_inputs(
        out["input_ogm"],
        out["features"],
        out["basic_dis"],
        out["noise_dis"],
        out["pair_target"],
        out["self_pair"],
    )
    for key in ("ogm", "logits", "gdas", "mask"):
        np.testing.assert_array_equal(again[key], out[key])


def test_rasterize_matches_forward(model: vn.Model) -> None:
    track = straight_scene(3, seed=4, t_future=12)
    history, future = track[:, :8].copy(), track[:, 8:].copy()
    r = vn.rasterize(history, future)
    f = model.forward(history)
    np.testing.assert_array_equal(r["ogm"], f["input_ogm"])
    for key in ("features", "basic_dis", "noise_dis", "pair_target", "self_pair", "origin"):
        np.testing.assert_array_equal(r[key], f[key])
    assert r["ogm_gt"].shape == (3, 12, 64, 64) and r["valid"].shape == (3, 12)
    assert r["ogm"].dtype == r["ogm_gt"].dtype == np.float32
    for key in ("ogm", "basic_dis", "noise_dis", "ogm_gt"):
        assert 0.0 <= r[key].min() and r[key].max() <= 1.0
    assert "ogm_gt" not in vn.rasterize(history)
    paper = vn.rasterize(history, config="paper")
    assert paper["ogm"].shape == (3, 8, 128, 128)
    wide = vn.rasterize(history, config={"grid": 32, "extent_m": 8.0})
    assert wide["ogm"].shape == (3, 8, 32, 32)
    assert vn.rasterize(history, config=model)["ogm"].shape == (3, 8, 64, 64)


def test_maps_anchored_on_constant_velocity_round_trip() -> None:
    """With `future_frame = "constant_velocity"` a straight walker's ground-truth maps peak on
    their origin, `ogm_gt_d` keeps the target-frame maps of the default, and decoding the ground
    truth with the returned `advance` gives the future back."""
    track = straight_scene(3, seed=6, t_future=12)
    history, future = track[:, :8].copy(), track[:, 8:].copy()
    cv = {"future_frame": "constant_velocity", "future_anchor": 0.5}
    r = vn.rasterize(history, future, config=cv)
    plain = vn.rasterize(history, future)
    assert "ogm_gt_d" not in plain and np.all(plain["advance"] == 0.0)
    np.testing.assert_array_equal(r["ogm_gt_d"], plain["ogm_gt"])
    np.testing.assert_allclose(np.linalg.norm(r["advance"], axis=1), 0.52, atol=1e-9)
    assert np.all(r["ogm_gt"][:, :, [31, 32]][:, :, :, [31, 32]] > 0.7)
    assert np.all(r["valid"] == 1.0)
    logits = np.log(r["ogm_gt"] + 1e-12).astype(np.float32)
    back = vn.decode(logits, r["origin"], r["heading"], config=cv, advance=r["advance"])
    np.testing.assert_allclose(back, future, atol=1e-3)


def test_loss(model: vn.Model) -> None:
    track = straight_scene(3, seed=5, t_future=12)
    losses = model.loss(track[:, :8].copy(), track[:, 8:].copy())
    assert set(losses) == {"l_r", "l_d", "l", "l_ce", "total"}
    cfg = model.config
    assert losses["l"] == pytest.approx(cfg["alpha"] * losses["l_r"] + cfg["beta"] * losses["l_d"])
    assert losses["total"] == pytest.approx(losses["l"] + cfg["lambda_ce"] * losses["l_ce"])
    assert all(np.isfinite(v) and v >= 0 for v in losses.values())


def test_ade_fde() -> None:
    gt = straight_scene(2, t_future=12)[:, 8:].copy()
    assert vn.ade_fde(gt, gt) == (0.0, 0.0)
    shifted = gt + np.array([3.0, 4.0])
    ade, fde = vn.ade_fde(shifted, gt)
    assert ade == pytest.approx(5.0) and fde == pytest.approx(5.0)
    ramp = gt.copy()
    ramp[:, :, 0] += np.arange(12) * 0.1
    ade, fde = vn.ade_fde(ramp, gt)
    assert ade == pytest.approx(0.55) and fde == pytest.approx(1.1)


FOLDS = ("eth", "hotel", "univ", "zara1", "zara2")
SHIPPED = ["visionnet-compact"] + [f"visionnet-compact-{f}" for f in FOLDS]


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_weights_load_with_training_metadata(name: str) -> None:
    m = vn.Model(REPO / "weights" / f"{name}.safetensors", threads=1)
    fold = name.removeprefix("visionnet-compact").removeprefix("-") or "general"
    assert m.training["trained"] is True and m.training["fold"] == fold
    assert m.training["dataset"] == "eth_ucy" and m.training["epochs"] > 0
    out = m.predict(straight_scene(3, seed=4))
    assert out.shape == (3, 12, 2) and np.isfinite(out).all()
