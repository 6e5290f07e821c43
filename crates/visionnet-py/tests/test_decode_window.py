"""The decoder-window selector of the reference (`training/visionnet_ref/decode_window.py`):
its scores agree with the engine's evaluator, and rewriting a file's window changes the
decoding and nothing else. Torch-free."""

from __future__ import annotations

import json
import shutil
import struct
import sys

import numpy as np
import pytest
import visionnet_py as vn
from conftest import HOTEL_SLICE, HOTEL_WEIGHTS, REPO, straight_scene

sys.path.insert(0, str(REPO / "training"))
from visionnet_ref import decode_window as dw  # noqa: E402
from visionnet_ref.cv_blend import blend  # noqa: E402


def test_scores_match_the_engine_evaluator(hotel_copy) -> None:
    files = sorted((HOTEL_SLICE / "hotel" / "test").iterdir())
    scores = dw.score_windows(hotel_copy, files, (7, 11), stride=20, threads=1,
                              centres=("argmax", "mean"))
    for key in scores:
        dw.set_decode_window(hotel_copy, key[0], {"chosen": key[0]}, key[1])
        r = vn.evaluate(
            HOTEL_SLICE, "hotel", weights=hotel_copy, split="test", stride=20, threads=1
        )
        ade, fde, n = scores[key]
        assert n == r["overall"]["targets"] > 0
        assert ade == pytest.approx(r["overall"]["ade"], rel=1e-9)
        assert fde == pytest.approx(r["overall"]["fde"], rel=1e-9)
    assert len({v[0] for v in scores.values()}) == 4


def test_centre_key_and_format_version(tmp_path) -> None:
    """A version 1 file that keeps the argmax centring stays version 1; writing `mean` lifts
    it to version 2, and the engine decodes it that way."""
    v1 = tmp_path / "v1.safetensors"
    shutil.copyfile(HOTEL_WEIGHTS, v1)
    header, body = dw.read_header(v1)
    meta = header["__metadata__"]
    config = json.loads(meta["config"])
    # The keys of later versions go too: a version 1 file has none of them.
    later = (
        "decode_centre", "standing_speed", "cv_blend", "cv_blend_crowd", "cv_blend_radius",
        "clearance", "clearance_holds_standing",
    )
    for key in later:
        config.pop(key, None)
    meta.update(config=json.dumps(config), format_version="1")
    raw = json.dumps(header, separators=(",", ":")).encode()
    raw += b" " * (-len(raw) % 8)
    v1.write_bytes(struct.pack("<Q", len(raw)) + raw + body)
    assert vn.Model(v1, threads=1).config["decode_centre"] == "argmax"
    dw.set_decode_window(v1, 7, {"chosen": 7}, "argmax")
    meta = dw.read_header(v1)[0]["__metadata__"]
    assert meta["format_version"] == "1" and "decode_centre" not in json.loads(meta["config"])
    before = vn.Model(v1, threads=1)
    dw.set_decode_window(v1, 7, {"chosen": 7}, "mean")
    meta = dw.read_header(v1)[0]["__metadata__"]
    assert meta["format_version"] == "2" and json.loads(meta["config"])["decode_centre"] == "mean"
    after = vn.Model(v1, threads=1)
    scene = straight_scene(4, seed=3)
    out = before.forward(scene)
    np.testing.assert_array_equal(out["logits"], after.forward(scene)["logits"])
    mean = vn.decode(out["logits"], out["origin"], out["heading"], config=after.config)
    np.testing.assert_array_equal(after.predict(scene), mean)
    assert not np.array_equal(before.predict(scene), mean)
    with pytest.raises(ValueError, match="decode_centre"):
        dw.set_decode_window(v1, 7, {}, "middle")
    dw.set_decode_window(v1, 7, {"chosen": 7}, "mean", val=(0.25, 0.5))
    training = vn.Model(v1, threads=1).training
    assert (training["val_ade"], training["val_fde"]) == (0.25, 0.5)


def test_rewrite_changes_only_the_window(hotel_copy) -> None:
    before = vn.Model(hotel_copy, threads=1)
    _, body_before = dw.read_header(hotel_copy)
    dw.set_decode_window(hotel_copy, 13, {"chosen": 13, "selected_on": "val"})
    after = vn.Model(hotel_copy, threads=1)
    _, body_after = dw.read_header(hotel_copy)
    assert body_before == body_after
    assert after.config["decode_window"] == 13
    assert {k: v for k, v in after.config.items() if k != "decode_window"} == {
        k: v for k, v in before.config.items() if k != "decode_window"
    }
    assert after.training["decode_window"] == {"chosen": 13, "selected_on": "val"}
    scene = straight_scene(4, seed=2)
    out_b, out_a = before.forward(scene), after.forward(scene)
    np.testing.assert_array_equal(out_b["logits"], out_a["logits"])
    cfg13 = {**before.config, "decode_window": 13}
    expect = vn.decode(out_b["logits"], out_b["origin"], out_b["heading"], config=cfg13)
    # Mixed with constant velocity by the file's `cv_blend` (no target stands still here).
    expect = blend(expect, scene, before.config["cv_blend"])
    np.testing.assert_allclose(after.predict(scene), expect, rtol=0, atol=1e-12)


def test_bad_inputs_are_named(hotel_copy, tmp_path) -> None:
    original = hotel_copy.read_bytes()
    with pytest.raises(ValueError, match="must be odd"):
        dw.set_decode_window(hotel_copy, 8, {})
    short = tmp_path / "short.safetensors"
    short.write_bytes(b"\x01\x02")
    with pytest.raises(ValueError, match="too short"):
        dw.set_decode_window(short, 7, {})
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(hotel_copy.read_bytes()[:100])
    with pytest.raises(ValueError, match="runs past the end"):
        dw.read_header(cut)
    assert hotel_copy.read_bytes() == original


def test_cli_refuses_test_split(hotel_copy) -> None:
    with pytest.raises(SystemExit):
        dw.main([str(hotel_copy), "--fold", "hotel", "--split", "test"])
