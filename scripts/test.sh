#!/usr/bin/env bash
# Runs every test of the project on a fresh machine: installs what the tests need (rustfmt,
# clippy, and a Python virtual environment with maturin, numpy, pytest, ruff and the `ray`
# extra's Ray, pyarrow and tqdm), then runs
# formatting and lint checks, the Rust test suite (parity with PyTorch from committed fixtures,
# pipeline, CLI) and the Python suite of `visionnet_py`. PyTorch is not needed: tests that
# want it skip with a reason.
set -euo pipefail
cd "$(dirname "$0")/.."

step() { printf '\n==> %s\n' "$*"; }

step "toolchain components"
rustup component add rustfmt clippy >/dev/null 2>&1 || echo "rustup: could not add rustfmt/clippy (continuing with what is installed)"

step "cargo fmt --check"
cargo fmt --all -- --check

step "cargo clippy"
cargo clippy --workspace --all-targets -- -D warnings

step "cargo doc (every intra-doc link resolves)"
RUSTDOCFLAGS="-D warnings" cargo doc --workspace --no-deps --document-private-items -q

step "cargo test"
cargo test --workspace

# The kernels run at the highest instruction-set level the CPU has (avx512, avx2, portable);
# VISIONNET_ISA caps it, so the parity tests run at every level this machine supports, with
# the same tolerances (a level above the CPU's runs at the CPU's).
for isa in portable avx2 avx512; do
    step "parity tests at VISIONNET_ISA=$isa"
    VISIONNET_ISA=$isa cargo test -p visionnet-core --lib
    VISIONNET_ISA=$isa cargo test -p visionnet-suite --test kernels --test network_parity --test trained_models
done

if [ -f crates/visionnet-py/pyproject.toml ]; then
    step "python environment (.venv)"
    [ -x .venv/bin/python ] || python3 -m venv .venv
    .venv/bin/python -m pip install -q --disable-pip-version-check maturin numpy pytest ruff safetensors \
        "ray[data,train]>=2.40" "pyarrow>=14" "tqdm>=4"
    step "build visionnet_py"
    .venv/bin/maturin develop --release -q -m crates/visionnet-py/Cargo.toml
    step "ruff"
    .venv/bin/ruff check training bench scripts crates/visionnet-py/python crates/visionnet-py/tests
    step "pytest"
    .venv/bin/python -m pytest -q crates/visionnet-py/tests
fi

step "all tests passed"
