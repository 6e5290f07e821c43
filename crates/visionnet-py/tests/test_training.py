"""The training data pipeline of the PyTorch reference (`training/visionnet_ref/data.py`):
the speed-scale augmentation leaves the data order alone and scales what the rasters see.
Needs torch (the reference's batches are torch tensors); skipped without it."""

from __future__ import annotations

import json
import math
import sys

import numpy as np
import pytest
from conftest import REPO, straight_scene

torch = pytest.importorskip("torch", reason="PyTorch not installed: training reference skipped")
sys.path.insert(0, str(REPO / "training"))
from visionnet_ref.config import preset  # noqa: E402
from visionnet_ref.data import Batches  # noqa: E402


def windows(count: int) -> list[dict]:
    out = []
    for k in range(count):
        pos = straight_scene(3, seed=k, t_future=12)
        out.append({"positions": pos, "widths": np.full(3, 0.5), "agent_ids": np.arange(3)})
    return out


def config() -> dict:
    return json.loads(preset("compact").to_json())


def test_scale_one_is_the_default_batches() -> None:
    wins, cfg = windows(6), config()
    plain = list(Batches(wins, cfg, batch=4, seed=3, reverse=True).epoch(0))
    scaled = list(Batches(wins, cfg, batch=4, seed=3, reverse=True, scale=1.0).epoch(0))
    assert len(plain) == len(scaled)
    for (_, _, a), (_, _, b) in zip(plain, scaled):
        for key in a:
            assert torch.equal(a[key], b[key]), key


def test_scale_multiplies_speeds_within_its_range() -> None:
    wins, cfg = windows(6), config()
    plain = list(Batches(wins, cfg, batch=4, seed=3).epoch(0))
    scaled = list(Batches(wins, cfg, batch=4, seed=3, scale=1.5).epoch(0))
    seen = []
    for (_, _, a), (_, _, b) in zip(plain, scaled):
        # Same targets in the same order (the factors are drawn after everything else); the
        # neighbour pairs may differ, as scaled neighbours leave or enter the grid.
        assert a["ogm"].shape == b["ogm"].shape
        # Each target's own pair; feature 2 is the speed v (SPEC §2), positive on these walks.
        own_a, own_b = a["features"][a["self_pair"]], b["features"][b["self_pair"]]
        ratio = (own_b[..., 2] / own_a[..., 2]).flatten()
        factor = float(ratio.median())
        assert torch.allclose(ratio, torch.full_like(ratio, factor), rtol=1e-4)
        assert 1 / 1.5 - 1e-6 <= factor <= 1.5 + 1e-6
        seen.append(factor)
    # Log-uniform draws: not all the same, none exactly 1.
    assert len({round(f, 6) for f in seen}) > 1
    assert all(abs(math.log(f)) > 0 for f in seen)


def test_maps_anchored_on_constant_velocity_in_the_reference() -> None:
    """Config files before format_version 3 read as the target frame; with
    `future_frame = "constant_velocity"` a batch carries the target-frame copy `ogm_gt_d`, which
    is what `L_d` reads, while `L_r` and `L_ce` read the moved `ogm_gt`."""
    from visionnet_ref.config import Config
    from visionnet_ref.losses import losses

    old = json.loads(preset("compact").to_json())
    del old["future_frame"], old["future_anchor"]
    cfg = Config.from_json(json.dumps(old))
    assert cfg.future_frame == "target" and cfg.future_anchor is None
    moved = preset("compact", future_frame="constant_velocity", future_anchor=0.5)
    assert Config.from_json(moved.to_json()) == moved
    wins = windows(2)
    (_, _, plain), = list(Batches(wins, config(), batch=6, seed=0).epoch(0))
    (_, _, batch), = list(Batches(wins, json.loads(moved.to_json()), batch=6, seed=0).epoch(0))
    assert "ogm_gt_d" not in plain
    assert torch.equal(batch["ogm_gt_d"], plain["ogm_gt"])
    assert not torch.equal(batch["ogm_gt"], plain["ogm_gt"])
    gen = torch.Generator().manual_seed(0)
    n, t, g = batch["ogm_gt"].shape[:3]
    out = {k: torch.rand(n, t, g, g, generator=gen) for k in ("ogm", "logits", "gdas", "mask")}
    split = losses(out, batch["ogm_gt"], batch["valid"], moved, ogm_gt_d=batch["ogm_gt_d"])
    only_moved = losses(out, batch["ogm_gt"], batch["valid"], moved)
    only_target = losses(out, batch["ogm_gt_d"], batch["valid"], moved)
    assert torch.equal(split["l_r"], only_moved["l_r"])
    assert torch.equal(split["l_ce"], only_moved["l_ce"])
    assert torch.equal(split["l_d"], only_target["l_d"])


def test_checkpoint_export_takes_the_average(tmp_path) -> None:
    from visionnet_ref.export import export, export_checkpoint
    from visionnet_ref.model import VisionNet
    from visionnet_ref.soup import read_weights

    torch.manual_seed(0)
    raw, averaged = VisionNet(preset("compact")), VisionNet(preset("compact"))
    like = tmp_path / "like.safetensors"
    export(raw.eval(), like, {"fold": "hotel", "epochs": 1.0, "seed": 0})
    ckpt = tmp_path / "last.pt"
    history = [{"epoch": 2.0, "val_ade": 0.5, "val_fde": 1.0}]
    state = {"step": 7, "history": history}
    torch.save({"model": raw.state_dict(), "ema": averaged.state_dict(), "state": state}, ckpt)
    out = tmp_path / "out.safetensors"
    assert export_checkpoint(ckpt, like, out) == history[-1]
    tensors, meta = read_weights(out)
    for name, value in averaged.state_dict().items():
        if not name.endswith("num_batches_tracked"):
            np.testing.assert_array_equal(tensors[name], value.numpy())
    training = json.loads(meta["training"])
    got = (training["epochs"], training["batches"], training["val_ade"], training["fold"])
    assert got == (2.0, 7, 0.5, "hotel")
    assert training["snapshot"].startswith("ema weights")
    # Without an average the raw weights are exported.
    torch.save({"model": raw.state_dict(), "state": state}, ckpt)
    export_checkpoint(ckpt, like, out)
    tensors, _ = read_weights(out)
    other = averaged.state_dict()
    differ = [k for k, v in raw.state_dict().items()
              if v.is_floating_point() and not torch.equal(v, other[k])]
    assert differ
    for name in differ:
        np.testing.assert_array_equal(tensors[name], raw.state_dict()[name].numpy())


def test_snapshots_of_a_short_run(tmp_path) -> None:
    """A two-batch run with --ema --snapshots leaves the average and the raw weights of its
    validation in the run's snapshots/ folder, and both load in the engine."""
    import visionnet_py as vn
    from conftest import FIXTURES
    from visionnet_ref import train

    data = tmp_path / "data"
    for split in ("train", "val"):
        d = data / "hotel" / split
        d.mkdir(parents=True)
        for f in sorted((FIXTURES / "hotel_slice" / "hotel" / "test").iterdir()):
            (d / f.name).symlink_to(f)
    run = tmp_path / "run"
    out = tmp_path / "best.safetensors"
    rc = train.main(["--data", str(data), "--fold", "hotel", "--stride", "40",
                     "--val-stride", "40", "--batch", "16", "--epochs", "1", "--threads", "1",
                     "--ema", "0.9", "--snapshots", "--run-dir", str(run), "--out", str(out)])
    assert rc in (0, None)
    snaps = sorted(p.name for p in (run / "snapshots").iterdir())
    assert snaps == ["epoch-1-raw.safetensors", "epoch-1.safetensors"]
    averaged = vn.Model(run / "snapshots" / "epoch-1.safetensors", threads=1)
    raw = vn.Model(run / "snapshots" / "epoch-1-raw.safetensors", threads=1)
    assert averaged.training["ema"] == 0.9 and "snapshot" in raw.training
    scene = straight_scene(3, seed=4)
    assert not np.array_equal(averaged.forward(scene)["logits"], raw.forward(scene)["logits"])
    # The best file is the average (the only validation so far).
    np.testing.assert_array_equal(vn.Model(out, threads=1).forward(scene)["logits"],
                                  averaged.forward(scene)["logits"])


def test_the_cv_prior_of_the_reference_is_the_engines() -> None:
    """Config files before format_version 4 have no prior; with `cv_prior` the reference adds
    the engine's prior to the logits: a network whose own logits are zero predicts constant
    velocity, and a trained-free network's logits equal the engine's to float32 rounding."""
    import visionnet_py as vp
    from visionnet_ref.config import Config
    from visionnet_ref.export import export
    from visionnet_ref.model import VisionNet, cv_log_prior

    old = json.loads(preset("compact").to_json())
    del old["cv_prior"]
    assert Config.from_json(json.dumps(old)).cv_prior is None
    cfg = preset("compact", cv_prior=0.1)
    assert Config.from_json(cfg.to_json()) == cfg
    history = straight_scene(4)
    r = vp.rasterize(history, config=json.loads(cfg.to_json()))
    feats = torch.from_numpy(r["features"])[torch.from_numpy(r["self_pair"])]
    prior = cv_log_prior(feats, cfg).numpy()
    decoded = vp.decode(prior, r["origin"], r["heading"], config=json.loads(cfg.to_json()))
    step = history[:, -1] - history[:, -2]
    cv = history[:, -1:, :] + np.arange(1, cfg.t_future + 1)[None, :, None] * step[:, None, :]
    assert np.abs(decoded - cv).max() < 0.01 * cfg.extent_m / cfg.grid
    torch.manual_seed(0)
    model = VisionNet(cfg).eval()
    path = REPO / "target" / "test_cv_prior.safetensors"
    export(model, path, {"trained": False})
    try:
        engine = vp.Model(str(path)).forward(history)
    finally:
        path.unlink(missing_ok=True)
    t = {k: torch.from_numpy(np.asarray(r[k])) for k in
         ("ogm", "features", "basic_dis", "noise_dis", "pair_target", "self_pair")}
    with torch.no_grad():
        out = model(**t)
    np.testing.assert_allclose(engine["logits"], out["logits"].numpy(), rtol=1e-5, atol=1e-4)


def test_turn_standing_turns_only_the_people_standing_still() -> None:
    """`--turn-standing V`: an agent whose last observed step is shorter than `V dt` gets a
    random heading (its last observed position moved to 1.5 mm from the one before it, in a
    random direction); walkers keep theirs, nothing moves further than that step, and a
    batch is the same every time it is drawn."""
    import visionnet_py as vp

    history = straight_scene(3)
    scene = np.concatenate([history, history[:, -1:].repeat(12, axis=1)], axis=1)
    scene[1, :] = scene[1, 0]  # agent 1 stands still the whole window
    cfg = config()
    win = {"positions": scene, "widths": np.full(3, 0.5), "agent_ids": np.arange(3)}
    b = Batches([win], cfg, batch=3, seed=0, turn_standing=0.1)
    rng = np.random.default_rng(1)
    turned = b._turn_standing(scene, rng)
    moved = np.abs(turned - scene).max(axis=(1, 2))
    assert moved[0] == 0.0 and moved[2] == 0.0 and 0.0 < moved[1] <= 1.5e-3 + 1e-12
    before = vp.rasterize(np.ascontiguousarray(scene[:, :8]), config=cfg)["heading"]
    after = vp.rasterize(np.ascontiguousarray(turned[:, :8]), config=cfg)["heading"]
    assert before[0] == after[0] and before[2] == after[2] and before[1] != after[1]
    (_, _, one), = list(b.epoch(0))
    (_, _, two), = list(b.epoch(0))
    assert torch.equal(one["features"], two["features"])
