"""Two builds of the timing program, run in turn: is a change faster, on a noisy machine?

    python3 bench/alternate.py time OLD NEW --preset compact --agents 10 --threads 1 --pairs 8
    python3 bench/alternate.py kernels OLD NEW --preset compact --threads 1 --pairs 8

OLD and NEW are copies of `target/release/examples/bench_predict` built before and after the
change (`cargo build --release --example bench_predict`, then copy the binary). The two run
one after the other, in turn first, `--pairs` times, so that a drift of the machine's speed
hits both alike.

- `time`: each run is `bench_predict time <weights> <inputs> <threads> <iters> - 3` on the
  harness's inputs (`bench/out/inputs_<preset>_<agents>.safetensors`, made by
  `bench/compare.py` or `bench_predict prepare <preset> <agents> 1 <file>`); the result is
  the median over the pairs of the ratio NEW / OLD of the runs' medians and, in brackets, of
  their fastest passes.
- `kernels`: each run is `bench_predict kernels <weights> 10 <threads> <iters>` (the
  heaviest conv and transposed conv of the preset, 10 images); the result is each kernel's
  median over the runs of its fastest pass, in GFLOP/s, for OLD and NEW.

The weights are the parity fixtures', `tests/fixtures/network_<preset>.weights.safetensors`.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def run(binary: str, args: list[str]) -> list[dict]:
    out = subprocess.run([binary, *args], capture_output=True, text=True, check=True).stdout
    return [json.loads(line) for line in out.splitlines() if line.startswith("{")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=["time", "kernels"])
    ap.add_argument("old", help="bench_predict built before the change")
    ap.add_argument("new", help="bench_predict built after the change")
    ap.add_argument("--preset", default="compact", choices=["compact", "paper"])
    ap.add_argument("--agents", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--pairs", type=int, default=8)
    ap.add_argument("--iters", type=int, default=None,
                    help="timed passes per run (default: 21 compact, 9 paper; kernels 20)")
    args = ap.parse_args()
    weights = str(ROOT / "tests" / "fixtures" / f"network_{args.preset}.weights.safetensors")
    if args.mode == "time":
        iters = args.iters or (21 if args.preset == "compact" else 9)
        inputs = ROOT / "bench" / "out" / f"inputs_{args.preset}_{args.agents}.safetensors"
        if not inputs.exists():
            raise SystemExit(f"{inputs} is missing: run bench/compare.py once, or "
                             f"bench_predict prepare {args.preset} {args.agents} 1 {inputs}")
        cmd = ["time", weights, str(inputs), str(args.threads), str(iters), "-", "3"]
    else:
        iters = args.iters or 20
        cmd = ["kernels", weights, "10", str(args.threads), str(iters)]
    results: dict[str, list[list[dict]]] = {"old": [], "new": []}
    for i in range(args.pairs):
        order = ["old", "new"] if i % 2 == 0 else ["new", "old"]
        for which in order:
            results[which].append(run(getattr(args, which), cmd))
        if args.mode == "time":
            (o,), (n,) = results["old"][-1], results["new"][-1]
            print(f"pair {i}: old {o['median_ms']:.2f} ({o['min_ms']:.2f}) ms, "
                  f"new {n['median_ms']:.2f} ({n['min_ms']:.2f}) ms", flush=True)
    med = statistics.median
    if args.mode == "time":
        pairs = list(zip(results["old"], results["new"]))
        by_median = med(n["median_ms"] / o["median_ms"] for (o,), (n,) in pairs)
        by_min = med(n["min_ms"] / o["min_ms"] for (o,), (n,) in pairs)
        print(f"{args.preset}, {args.agents} agents, {args.threads} thread(s), {args.pairs} pairs: "
              f"new / old = {by_median:.3f} ({by_min:.3f} by the fastest passes)")
    else:
        names = [k["kernel"] for k in results["old"][0]]
        for name in names:
            best = {w: med(k["best_gflops"] for r in results[w] for k in r if k["kernel"] == name)
                    for w in ("old", "new")}
            print(f"{name}: old {best['old']:.1f}, new {best['new']:.1f} GFLOP/s "
                  f"(median over {args.pairs} runs of each run's fastest pass)")


if __name__ == "__main__":
    main()
