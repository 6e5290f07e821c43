#!/usr/bin/env bash
# Trains the shipped models: the general model (all folds' distinct train files, selected on
# their val files) and one per ETH/UCY fold, `compact` preset. Every run checkpoints every few
# minutes; run this script again to go on where it stopped (--resume). Budget knobs:
# EPOCHS (default 1), STRIDE (training window stride, default 4), MAX_MINUTES per run.
# Needs torch and visionnet_py (maturin develop) in the Python environment.
set -euo pipefail
cd "$(dirname "$0")/.."
EPOCHS=${EPOCHS:-1}
STRIDE=${STRIDE:-4}
MAX_MINUTES=${MAX_MINUTES:-}
extra=()
[ -n "$MAX_MINUTES" ] && extra+=(--max-minutes "$MAX_MINUTES")
export PYTHONPATH="crates/visionnet-py/python:training${PYTHONPATH:+:$PYTHONPATH}"
for fold in general eth hotel univ zara1 zara2; do
    out=weights/visionnet-compact-$fold.safetensors
    python3 -m visionnet_ref.train --fold "$fold" --epochs "$EPOCHS" --stride "$STRIDE" \
        --val-stride 10 --checkpoint-minutes 4 --out "$out" --resume "${extra[@]}"
done
