"""Parity of the networks with the PyTorch reference.

The committed fixtures `tests/fixtures/network_<case>.{weights,case}.safetensors` (repo root)
were written by `python3 training/make_network_fixtures.py` (seed 7; random init, BatchNorm
with random statistics, eval mode): the case file holds the inputs and PyTorch's `out.ogm`,
`out.gdas`, `out.mask`. Tolerance: max abs error 1e-4 on every map, as in
tests/network_parity.rs. The live comparison runs the reference itself when torch imports.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest
import visionnet_py as vn
from conftest import FIXTURES, REPO, straight_scene

MAP_TOL = 1e-4
CASES = [
    "compact",
    "compact_use_noise_dis-False",
    "compact_use_basic_dis-False_use_noise_dis-False",
]
INPUTS = ("ogm", "features", "basic_dis", "noise_dis", "pair_target", "self_pair")


@pytest.mark.parametrize("case", CASES)
def test_forward_inputs_matches_fixture(case: str) -> None:
    st = pytest.importorskip("safetensors.numpy", reason="pip install safetensors to read fixtures")
    weights = FIXTURES / f"network_{case}.weights.safetensors"
    case_file = FIXTURES / f"network_{case}.case.safetensors"
    if not (weights.is_file() and case_file.is_file()):
        pytest.skip(f"fixture network_{case} not found in {FIXTURES}")
    data = st.load_file(str(case_file))
    model = vn.Model(weights, threads=2)
    out = model.forward_inputs(*(data[k] for k in INPUTS))
    assert out["ogm"].shape == data["out.ogm"].shape
    assert np.abs(out["ogm"] - data["out.ogm"]).max() <= MAP_TOL
    if "out.gdas" in data:
        assert np.abs(out["gdas"] - data["out.gdas"]).max() <= MAP_TOL
        assert np.abs(out["mask"] - data["out.mask"]).max() <= MAP_TOL
    else:
        assert "gdas" not in out and "mask" not in out


def test_live_torch_reference() -> None:
    torch = pytest.importorskip("torch", reason="PyTorch not installed: live reference skipped")
    sys.path.insert(0, str(REPO / "training"))
    try:
        from visionnet_ref.export import load
    finally:
        sys.path.pop(0)
    path = REPO / "weights" / "visionnet-compact.safetensors"
    reference, _ = load(path)
    model = vn.Model(path, threads=2)
    history = straight_scene(4, seed=11)
    inputs = vn.rasterize(history, config=model)
    ours = model.forward_inputs(*(inputs[k] for k in INPUTS))
    with torch.inference_mode():
        theirs = reference(**{k: torch.from_numpy(inputs[k]) for k in INPUTS})
    for key in ("ogm", "gdas", "mask"):
        if key in theirs:
            assert np.abs(ours[key] - theirs[key].numpy()).max() <= MAP_TOL, key
