"""The decoder-window selector of the reference (`training/visionnet_ref/decode_window.py`):
its scores agree with the engine's evaluator, and rewriting a file's window changes the
decoding and nothing else. Torch-free."""

from __future__ import annotations

import shutil
import sys

import numpy as np
import pytest
import visionnet_py as vn
from conftest import FIXTURES, REPO, straight_scene

sys.path.insert(0, str(REPO / "training"))
from visionnet_ref import decode_window as dw  # noqa: E402

HOTEL_SLICE = FIXTURES / "hotel_slice"
HOTEL_WEIGHTS = REPO / "weights" / "visionnet-compact-hotel.safetensors"


@pytest.fixture
def hotel_copy(tmp_path):
    dst = tmp_path / "hotel.safetensors"
    shutil.copyfile(HOTEL_WEIGHTS, dst)
    return dst


def test_scores_match_the_engine_evaluator(hotel_copy) -> None:
    files = sorted((HOTEL_SLICE / "hotel" / "test").iterdir())
    scores = dw.score_windows(hotel_copy, files, (7, 11), stride=20, threads=1)
    for k in (7, 11):
        dw.set_decode_window(hotel_copy, k, {"chosen": k})
        r = vn.evaluate(
            HOTEL_SLICE, "hotel", weights=hotel_copy, split="test", stride=20, threads=1
        )
        ade, fde, n = scores[k]
        assert n == r["overall"]["targets"] > 0
        assert ade == pytest.approx(r["overall"]["ade"], rel=1e-9)
        assert fde == pytest.approx(r["overall"]["fde"], rel=1e-9)
    assert scores[7] != scores[11]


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
    np.testing.assert_array_equal(after.predict(scene), expect)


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
