"""Shared fixtures of the visionnet_py suite: paths of the repository, the CLI binary (tests
that need it skip with a reason when it is not built), the ETH/UCY data shipped in
data/eth_ucy (a test that needs it fails when it is missing), small scenes, a copy of the
hotel model to rewrite, and one local Ray instance (2 CPUs) for the whole session (tests that
need it skip where Ray is not installed)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import visionnet_py as vn

REPO = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(REPO / "training"))
from visionnet_ref.clearance import set_clearance  # noqa: E402
from visionnet_ref.weights_file import read_header, write_header  # noqa: E402

FIXTURES = REPO / "tests" / "fixtures"
DATA = REPO / "data" / "eth_ucy"
# The last quarter of the hotel test scene, and the hotel fold's shipped model.
HOTEL_SLICE = FIXTURES / "hotel_slice"
HOTEL_WEIGHTS = REPO / "weights" / "visionnet-compact-hotel.safetensors"


def straight_scene(n: int, seed: int = 0, t_obs: int = 8, t_future: int = 0) -> np.ndarray:
    """`n` walkers at ~1.3 m/s on nearby straight lines: float64 [n, t_obs + t_future, 2]."""
    rng = np.random.default_rng(seed)
    start = rng.uniform(-3.0, 3.0, size=(n, 1, 2))
    angle = rng.uniform(0.0, 2.0 * np.pi, size=(n, 1, 1))
    step = 0.4 * 1.3 * np.concatenate([np.cos(angle), np.sin(angle)], axis=2)
    t = np.arange(t_obs + t_future, dtype=np.float64)[None, :, None]
    return np.ascontiguousarray(start + t * step)


def as_older_file(path: Path, format_version: int, *keys: str) -> None:
    """Rewrites a weights file's metadata in place as a file of `format_version` has it: without
    the config `keys` (those that came after that version)."""
    header, body = read_header(path)
    config = json.loads(header["__metadata__"]["config"])
    for key in keys:
        config.pop(key, None)
    header["__metadata__"].update(config=json.dumps(config), format_version=str(format_version))
    write_header(path, header, body)


@pytest.fixture
def hotel_copy(tmp_path: Path) -> Path:
    """A copy of the hotel fold's shipped weights file, for tests that rewrite its metadata,
    without its `clearance`: the selectors of the settings before it (`decode_window`,
    `standing_speed`, `cv_blend`) score the positions before the predictions are kept apart,
    as `training/train_all.sh` runs them, the clearance last."""
    dst = tmp_path / "hotel.safetensors"
    shutil.copyfile(HOTEL_WEIGHTS, dst)
    set_clearance(dst, None, {"note": "removed for the tests"})
    return dst


@pytest.fixture(scope="session")
def model() -> vn.Model:
    return vn.Model(threads=2)


@pytest.fixture(scope="session")
def cli() -> Path:
    """The `visionnet` binary: $VISIONNET_CLI, else the newest of
    {$CARGO_TARGET_DIR,target}/{release,debug}/visionnet (so that a release binary left from an
    older build, with older weights compiled in, does not stand in for the one `cargo test`
    just built), else on PATH."""
    target = os.environ.get("CARGO_TARGET_DIR")
    built = [
        Path(root) / profile / "visionnet"
        for root in [target, REPO / "target"]
        if root
        for profile in ("release", "debug")
    ]
    built = sorted((b for b in built if b.is_file()), key=lambda b: b.stat().st_mtime, reverse=True)
    candidates = [os.environ.get("VISIONNET_CLI"), *built, shutil.which("visionnet")]
    for c in candidates:
        if c and Path(c).is_file() and os.access(c, os.X_OK):
            probe = subprocess.run([str(c), "--help"], capture_output=True, text=True)
            if probe.returncode == 0 and "predict" in probe.stdout:
                return Path(c)
    pytest.skip(
        "visionnet CLI not built (cargo build -p visionnet-cli --release, or set VISIONNET_CLI)"
    )


@pytest.fixture(scope="session")
def data_dir() -> Path:
    if not (DATA / "zara1" / "test").is_dir():
        pytest.fail(f"ETH/UCY data missing from {DATA} (data/eth_ucy is part of the repository)")
    return DATA


@pytest.fixture(scope="session")
def ray_local():
    """A local Ray instance with 2 CPUs, shared by every test of the session; its workers find
    the PyTorch reference in training/ (for the data-parallel training test)."""
    ray = pytest.importorskip(
        "ray", reason="Ray is not installed (pip install './crates/visionnet-py[ray]')")
    pytest.importorskip("pyarrow", reason="pyarrow is not installed (the ray extra has it)")
    env = {"env_vars": {"PYTHONPATH": str(REPO / "training")}}
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, runtime_env=env)
    yield ray
    ray.shutdown()
