#!/usr/bin/env bash
# Trains the shipped models with the recipes they were shipped with (docs/training.md): the
# general model (all folds' distinct train files, selected on their val files) and one per
# ETH/UCY fold, `compact` preset, window stride 4, Adam 1e-3, batch 16. Every run checkpoints
# every few minutes; run this script again to go on where it stopped (--resume).
# MAX_MINUTES caps each run (it pauses cleanly; run again to go on). THREADS (default 2).
# Needs torch and visionnet_py (maturin develop) in the Python environment.
set -euo pipefail
cd "$(dirname "$0")/.."
MAX_MINUTES=${MAX_MINUTES:-}
THREADS=${THREADS:-2}
extra=()
[ -n "$MAX_MINUTES" ] && extra+=(--max-minutes "$MAX_MINUTES")
export PYTHONPATH="crates/visionnet-py/python:training${PYTHONPATH:+:$PYTHONPATH}"

# model   epochs   learning-rate schedule   augmentation (reverse: --reverse, time reversal)   then   soup
# "then": the lengths a later run took the finished one on to, comma-separated (--epochs N
# --resume: the cosine is recomputed over the new length, a warm restart); the file is exported
# again only where val beats the run's best so far. "-": none. A length written `N+ema` (in
# the epochs column too) runs with --ema 0.995 (validate and export an average of the weights,
# started at that point when the run had none).
# "soup": the stages whose snapshots (every run here writes them, --snapshots) are averaged
# into the shipped file by visionnet_ref.soup, written only where the average wins on val;
# `N` is the scored weights at N epochs (the average where the run had --ema by then),
# `N-raw` the raw weights beside an average. "-": none. Last, each file's decoder centring
# (argmax or mean) is chosen on val (visionnet_ref.decode_window), then the speed below which
# a target is predicted by constant velocity (visionnet_ref.standing), then the weights by which
# each future step mixes the decoded positions with constant velocity (visionnet_ref.cv_blend),
# then the distance the predictions of one scene are kept apart, people standing still holding
# their place (visionnet_ref.clearance).
recipes="
general   2        cosine                   reverse                                            4,5+ema              -
eth       2        cosine                   reverse                                            4,5+ema,6+ema,7+ema  5,6,7
hotel     1        cosine                   reverse                                            2,3+ema,4+ema        2,3,4
univ      8+ema    cosine                   reverse                                            -                    -
zara1     2        cosine                   reverse                                            4,5+ema,6+ema,7+ema  5,6,7
zara2     2+ema    cosine                   none                                               3+ema                2-raw,2,3
"
while read -r fold epochs schedule augmentation then soup; do
    [ -z "$fold" ] && continue
    sched=()
    [ "$schedule" = cosine ] && sched=(--lr-final 1e-4)
    [ "$augmentation" = reverse ] && sched+=(--reverse)
    out=weights/visionnet-compact-$fold.safetensors
    [ "$fold" = general ] && out=weights/visionnet-compact.safetensors
    ema=()
    for stage in "$epochs" ${then//,/ }; do
        [ "$stage" = - ] && continue
        total=${stage%+ema}
        [ "$total" != "$stage" ] && ema=(--ema 0.995)
        rc=0
        python3 -m visionnet_ref.train --fold "$fold" --epochs "$total" --stride 4 --val-stride 10 \
            --threads "$THREADS" --checkpoint-minutes 4 --out "$out" --resume --snapshots "${sched[@]}" "${ema[@]}" \
            "${extra[@]}" < /dev/null || rc=$?
        # 75: paused by MAX_MINUTES; the next call of this script goes on from here.
        [ "$rc" = 75 ] && { echo "$fold paused at $total epochs; run this script again to go on"; exit 0; }
        [ "$rc" = 0 ] || exit "$rc"
    done
    if [ "$soup" != - ]; then
        snaps=()
        for s in ${soup//,/ }; do snaps+=("training/runs/compact-$fold/snapshots/epoch-$s.safetensors"); done
        python3 -m visionnet_ref.soup "${snaps[@]}" --fold "$fold" --out "$out" --threads "$THREADS"
    fi
    # The decoder's window centring, chosen on the val windows training validated on.
    python3 -m visionnet_ref.decode_window "$out" --fold "$fold" --stride 10 --candidates 7 \
        --centres argmax,mean --threads "$THREADS"
    # People standing still by constant velocity below the speed val prefers (or none).
    python3 -m visionnet_ref.standing "$out" --fold "$fold" --stride 10 --threads "$THREADS"
    # The decoded positions mixed with constant velocity, a weight per future step and per
    # crowd (the others within 1.5 m: none, 1, 2, 3 or more), on every val window (stride 1).
    python3 -m visionnet_ref.cv_blend "$out" --fold "$fold" --threads "$THREADS" \
        --crowd-radius 1.5 --crowd-rows 3
    # The predictions kept apart by the widest clearance that costs at most 0.25% of val ADE,
    # on every val window, the targets standing still holding their place.
    python3 -m visionnet_ref.clearance "$out" --fold "$fold" --threads "$THREADS"
done <<< "$recipes"
