"""The weight averager of the reference (`training/visionnet_ref/soup.py`): the mean is taken
tensor by tensor, mismatched files are refused with the reason, and the average is written
only where it wins on val. Torch-free."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
import visionnet_py as vn
from conftest import FIXTURES, REPO, straight_scene

sys.path.insert(0, str(REPO / "training"))
from visionnet_ref import soup  # noqa: E402

HOTEL = REPO / "weights" / "visionnet-compact-hotel.safetensors"
ZARA1 = REPO / "weights" / "visionnet-compact-zara1.safetensors"


@pytest.fixture
def val_data(tmp_path):
    """A data folder whose fold `hotel` has the committed hotel slice as its val split."""
    val = tmp_path / "data" / "hotel" / "val"
    val.mkdir(parents=True)
    for f in sorted((FIXTURES / "hotel_slice" / "hotel" / "test").iterdir()):
        (val / f.name).symlink_to(f)
    return tmp_path / "data"


def test_mean_is_taken_tensor_by_tensor(tmp_path) -> None:
    mean, metas = soup.average([HOTEL, ZARA1])
    a, _ = soup.read_weights(HOTEL)
    b, _ = soup.read_weights(ZARA1)
    assert set(mean) == set(a) and len(metas) == 2
    for name in a:
        expect = ((a[name].astype(np.float64) + b[name]) / 2).astype(np.float32)
        np.testing.assert_array_equal(mean[name], expect)
    # Written and read back by the engine: the file loads and runs.
    out = tmp_path / "mean.safetensors"
    soup.write_weights(out, mean, metas[-1])
    back, meta = soup.read_weights(out)
    assert meta == metas[-1]
    for name in mean:
        np.testing.assert_array_equal(back[name], mean[name])
    model = vn.Model(out, threads=1)
    assert np.isfinite(model.forward(straight_scene(3, seed=1))["logits"]).all()


def test_a_file_averaged_with_itself_is_itself() -> None:
    mean, _ = soup.average([HOTEL, HOTEL])
    a, _ = soup.read_weights(HOTEL)
    for name in a:
        np.testing.assert_array_equal(mean[name], a[name])


def test_mismatched_files_are_refused(tmp_path) -> None:
    tensors, meta = soup.read_weights(HOTEL)
    name = sorted(tensors)[0]
    wrong_shape = tmp_path / "shape.safetensors"
    soup.write_weights(wrong_shape, {**tensors, name: np.zeros((1, 2), np.float32)}, meta)
    with pytest.raises(ValueError, match=f"tensor {name} has shape"):
        soup.average([HOTEL, wrong_shape])
    missing = tmp_path / "missing.safetensors"
    soup.write_weights(missing, {k: v for k, v in tensors.items() if k != name}, meta)
    with pytest.raises(ValueError, match=f"missing \\['{name}'\\]"):
        soup.average([HOTEL, missing])
    config = json.loads(meta["config"])
    other = tmp_path / "config.safetensors"
    soup.write_weights(other, tensors, {**meta, "config": json.dumps({**config, "beta": 0.5})})
    with pytest.raises(ValueError, match="config differs .* in \\['beta'\\]"):
        soup.average([HOTEL, other])
    with pytest.raises(ValueError, match="at least two"):
        soup.average([HOTEL])
    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes(HOTEL.read_bytes()[:1000])
    with pytest.raises(ValueError, match="truncated.safetensors"):
        soup.average([HOTEL, truncated])


def test_written_only_where_it_wins_on_val(tmp_path, val_data, capsys) -> None:
    out = tmp_path / "out.safetensors"
    args = [str(HOTEL), str(HOTEL), "--fold", "hotel", "--data", str(val_data),
            "--val-stride", "20", "--threads", "1", "--out", str(out)]
    # The average of a file with itself scores what the file scores: not lower, not written.
    assert soup.main(args) == 0
    assert not out.exists()
    assert "not written" in capsys.readouterr().out
    assert soup.main(args + ["--force"]) == 0
    printed = capsys.readouterr().out
    assert "wrote the average" in printed
    model = vn.Model(out, threads=1)
    record = model.training["soup"]
    assert [s["file"] for s in record["sources"]] == [HOTEL.name, HOTEL.name]
    r = vn.evaluate(val_data, "hotel", weights=HOTEL, split="val", stride=20, threads=1)
    assert model.training["val_ade"] == pytest.approx(r["overall"]["ade"], rel=1e-9)
    assert record["sources"][0]["val_ade"] == pytest.approx(r["overall"]["ade"], abs=1e-5)


def test_inputs_are_scored_decoded_as_the_average(tmp_path, val_data, capsys) -> None:
    """An input that decodes differently from the last one is scored decoded the last one's
    way, so the comparison is between weights, not decoders."""
    tensors, meta = soup.read_weights(HOTEL)
    config = json.loads(meta["config"])
    other = "argmax" if config["decode_centre"] == "mean" else "mean"
    first = tmp_path / "first.safetensors"
    soup.write_weights(first, tensors,
                       {**meta, "config": json.dumps({**config, "decode_centre": other})})
    out = tmp_path / "out.safetensors"
    assert soup.main([str(first), str(HOTEL), "--fold", "hotel", "--data", str(val_data),
                      "--val-stride", "20", "--threads", "1", "--out", str(out), "--force"]) == 0
    assert "(decoded as the last input)" in capsys.readouterr().out
    record = vn.Model(out, threads=1).training["soup"]["sources"]
    assert record[0]["val_ade"] == record[1]["val_ade"]
