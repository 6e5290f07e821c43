#!/usr/bin/env bash
# Checks that a change left the engine's outputs bit-identical: builds the harness's timing
# program (examples/bench_predict.rs) at BASE (a git revision; default HEAD~1) in a worktree
# and at the working tree, and compares the logits of one forward pass byte for byte (`cmp`)
# on the built-in model and a fold model (`compact`), on the `paper` network fixture and on a
# fixture without N-DIS, at one and two threads, at every instruction-set level this CPU has.
#
#   bash scripts/same_outputs.sh [BASE]
#
# Exits non-zero if any pair differs. Needs only cargo; the base build goes to
# target/same-outputs-base (about two minutes the first time).
set -euo pipefail
cd "$(dirname "$0")/.."
base=${1:-HEAD~1}
work=$(mktemp -d)
trap 'git worktree remove --force "$work/base" >/dev/null 2>&1 || true; rm -rf "$work"' EXIT

git worktree add -q --detach "$work/base" "$base"
echo "building bench_predict at $base and at the working tree"
CARGO_TARGET_DIR="$(pwd)/target/same-outputs-base" cargo build --release -q \
    --manifest-path "$work/base/Cargo.toml" --example bench_predict
cargo build --release -q --example bench_predict
old=target/same-outputs-base/release/examples/bench_predict
new=target/release/examples/bench_predict

"$new" prepare compact 10 0 "$work/compact10.safetensors" >/dev/null
"$new" prepare compact 3 1 "$work/compact3.safetensors" >/dev/null
"$new" prepare paper 10 0 "$work/paper10.safetensors" >/dev/null

cases=(
    "weights/visionnet-compact.safetensors $work/compact10.safetensors"
    "weights/visionnet-compact-univ.safetensors $work/compact3.safetensors"
    "tests/fixtures/network_paper.weights.safetensors $work/paper10.safetensors"
    "tests/fixtures/network_compact_use_noise_dis-False.weights.safetensors $work/compact3.safetensors"
)
# The levels this CPU has (a level above it would run at the CPU's own, so it is left out).
levels=(portable)
flags=$(grep -m1 '^flags' /proc/cpuinfo 2>/dev/null || true)
if [[ $flags == *" avx2"* && $flags == *" fma"* ]]; then levels+=(avx2); fi
if [[ $flags == *" avx512f"* && $flags == *" avx512dq"* && $flags == *" avx512vl"* ]]; then
    levels+=(avx512)
fi

fail=0
for isa in "${levels[@]}"; do
    for case in "${cases[@]}"; do
        read -r weights inputs <<<"$case"
        for threads in 1 2; do
            VISIONNET_ISA=$isa "$old" time "$weights" "$inputs" "$threads" 1 "$work/old.bin" 0 >/dev/null
            VISIONNET_ISA=$isa "$new" time "$weights" "$inputs" "$threads" 1 "$work/new.bin" 0 >/dev/null
            if cmp -s "$work/old.bin" "$work/new.bin"; then verdict=identical; else verdict=DIFFERENT; fail=1; fi
            printf '%-8s %-58s %-20s %d thread(s): %s\n' "$isa" "$(basename "$weights")" \
                "$(basename "$inputs")" "$threads" "$verdict"
        done
    done
done
exit $fail
