#!/usr/bin/env bash
# Builds the engine for aarch64 (64-bit ARM, the portable level: NEON is in the target's
# baseline, so the compiler's vectorised loops and `mul_add` are NEON code) and runs its unit
# tests and the parity tests against the committed PyTorch fixtures under QEMU user-mode
# emulation, with the same tolerances as on x86-64. Times under emulation mean nothing.
#
# Needs a Debian-like system where apt-get can install the cross linker and QEMU (run as root
# or with sudo), and rustup. `--all` adds the trained-model tests (about 6 minutes emulated).
set -euo pipefail
cd "$(dirname "$0")/.."

step() { printf '\n==> %s\n' "$*"; }
SUDO=""
[ "$(id -u)" = 0 ] || SUDO="sudo"

step "rust target and cross tools"
rustup target add aarch64-unknown-linux-gnu
if ! command -v aarch64-linux-gnu-gcc >/dev/null || ! command -v qemu-aarch64 >/dev/null; then
    $SUDO apt-get install -y -q gcc-aarch64-linux-gnu qemu-user \
        || { $SUDO apt-get update -q && $SUDO apt-get install -y -q gcc-aarch64-linux-gnu qemu-user; }
fi

export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER="qemu-aarch64 -L /usr/aarch64-linux-gnu"
target=(--target aarch64-unknown-linux-gnu)

step "cargo clippy (aarch64)"
cargo clippy "${target[@]}" -p visionnet-core -p visionnet-cli --all-targets -- -D warnings

step "unit tests of visionnet-core (aarch64, emulated)"
cargo test "${target[@]}" -p visionnet-core --lib

tests=(--test kernels --test network_parity)
[ "${1:-}" = "--all" ] && tests+=(--test trained_models)
step "parity tests (aarch64, emulated): ${tests[*]}"
cargo test "${target[@]}" -p visionnet-suite "${tests[@]}"

step "aarch64 checks passed"
