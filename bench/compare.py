"""Side-by-side latency of the Rust engine, PyTorch eager and ONNX Runtime on one scene.

    python3 bench/compare.py --threads 1 2 --agents 10 50 --preset compact paper
    python3 bench/compare.py --threads 1 --agents 10 --interleave 60
    python3 bench/compare.py --threads 1 2 --agents 10 --preset compact --isa avx2 portable --interleave 30

`--isa` gives a row per instruction-set level of the engine (each level its own process,
VISIONNET_ISA set, timed in the same rounds or turns as the peers); `--peers-isa avx2` sets
ONEDNN_MAX_CPU_ISA, MKL_ENABLE_INSTRUCTIONS and ATEN_CPU_CAPABILITY for the torch and ORT
processes (PyTorch honours them, and the header prints the levels it reports under them;
ONNX Runtime's MLAS picks its kernels from the CPU).

For each preset (weights: tests/fixtures/network_<preset>.weights.safetensors, the parity
fixtures) and each scene size, the Rust timing program (examples/bench_predict.rs) draws a
scene of synthetic walkers, rasterises it with the engine (scene::build_inputs) and writes
the network inputs once to a .safetensors file; the three targets then run the same forward
pass on those same inputs, each in its own process (so peak RSS is per target, read with
os.wait4), at each thread count:

- rust:  `VisionNet::forward` in a rayon pool of `--threads` workers (the `scene` column
  times `VisionNet::predict_scene`: rasterisation + forward + decoding);
- torch: the reference model (training/visionnet_ref), `torch.inference_mode`,
  `torch.set_num_threads`;
- ort:   the reference exported to ONNX (opset 18), `intra_op_num_threads`, all graph
  optimisations.

Latency is the median over `--iters` runs after `--warmup` untimed ones (3 by default, the
same for all three). One warm-up was not enough to reach the steady state: at two threads,
compact, 10 agents, the engine's first timed pass after one warm-up took 41-49 ms and the
later ones 20-27 ms (`bench_predict time` lists every timed pass). With `--rounds R` the three
targets run in turn R times (rust, torch, ort, rust, torch, ort, ...), so that a drift of the
machine's speed hits all three alike; the table then quotes the median over the rounds of
each target's latency, and the speed-up is the median of the per-round ratios. GFLOP/s is the engine's
analytic FLOP count (2 x multiply-adds of every conv / transposed conv / linear layer) over
its median; the GEMM peak is the best of the engine's sgemm and torch.mm at n = 2048 on the
same thread count, measured in the same run. The outputs are checked against torch's.

With `--interleave N` the rounds give way to one process per target held open for the row:
each starts and warms up in turn (`--serve`: "ready", then one timed pass per line on stdin),
then the driver asks rust, torch and ort for one pass each, in turn, N times, and the
speed-up is the median of the N per-turn ratios (quartiles printed after the table). On a
machine whose speed changes from one second to the next this pairs each engine pass with
torch and ORT passes a second or two apart, where rounds pair processes tens of seconds
apart; the `scene` column is not measured in this mode (`-`).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "out"


# ---------------------------------------------------------------- workers (own processes)


def passes(args, run) -> tuple[list[float], object]:
    """`args.warmup` untimed calls of `run`, then the timed ones: `args.iters` of them, or with
    `--serve` one per line read from stdin (its milliseconds printed at once, "ready" first),
    until stdin closes. Returns the times and the last output."""
    for _ in range(args.warmup):
        out = run()
    times = []
    if args.serve:
        print("ready", flush=True)
        for _ in sys.stdin:
            t0 = time.perf_counter()
            out = run()
            times.append((time.perf_counter() - t0) * 1e3)
            print(f"{times[-1]:.4f}", flush=True)
    else:
        for _ in range(args.iters):
            t0 = time.perf_counter()
            out = run()
            times.append((time.perf_counter() - t0) * 1e3)
    return times, out


def worker_torch(args) -> None:
    import torch

    sys.path.insert(0, str(ROOT / "training"))
    from safetensors.torch import load_file
    from visionnet_ref.export import load

    torch.set_num_threads(args.threads)
    model, _ = load(args.weights)
    inputs = load_file(args.inputs)
    inputs.pop("positions")
    with torch.inference_mode():
        times, out = passes(args, lambda: model(**inputs))
    if args.logits:
        out["logits"].numpy().astype("float32").tofile(args.logits)
    if not args.serve:
        print(json.dumps({"times_ms": times}))


def worker_export(args) -> None:
    import torch

    sys.path.insert(0, str(ROOT / "training"))
    from safetensors.torch import load_file
    from visionnet_ref.export import load

    model, _ = load(args.weights)
    inputs = load_file(args.inputs)
    inputs.pop("positions")
    names = ["ogm", "features", "basic_dis", "noise_dis", "pair_target", "self_pair"]

    # Eq. 16 as one max per target over its (static) rows instead of scatter_reduce, which the
    # ONNX exporter turns into a graph ORT cannot shape-infer; same arithmetic (max is exact).
    net = getattr(model, "interaction", None)
    rows = [torch.nonzero(inputs["pair_target"] == i).flatten() for i in range(inputs["ogm"].shape[0])]

    def interaction_forward(features, basic_dis, noise_dis, pair_target, num_targets):
        fused = torch.nn.functional.relu(net.c_p(net.driving_spaces(features, basic_dis, noise_dis)))
        m = torch.stack([fused.index_select(0, r).amax(0) for r in rows])
        return torch.sigmoid(net.decode_k(net.encode_k(m)))

    if hasattr(model, "interaction"):
        net.forward = interaction_forward

    class Wrapped(torch.nn.Module):
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, ogm, features, basic_dis, noise_dis, pair_target, self_pair):
            out = self.m(ogm, features, basic_dis, noise_dis, pair_target, self_pair)
            return out["logits"], out["ogm"]

    import warnings

    warnings.filterwarnings("ignore", category=DeprecationWarning)
    with torch.no_grad():
        torch.onnx.export(
            Wrapped(model).eval(),
            tuple(inputs[n] for n in names),
            args.onnx,
            input_names=names,
            output_names=["logits", "ogm_hat"],
            opset_version=18,
            dynamo=False,
        )
    print(json.dumps({"onnx": args.onnx}))


def worker_ort(args) -> None:
    import numpy as np
    import onnxruntime as ort
    from safetensors.numpy import load_file

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = args.threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    sess = ort.InferenceSession(args.onnx, opts, providers=["CPUExecutionProvider"])
    inputs = load_file(args.inputs)
    feed = {i.name: inputs[i.name] for i in sess.get_inputs()}
    times, out = passes(args, lambda: sess.run(None, feed))
    if args.logits:
        np.asarray(out[0], dtype=np.float32).tofile(args.logits)
    if not args.serve:
        print(json.dumps({"times_ms": times}))


def worker_torch_sgemm(args) -> None:
    import torch

    torch.set_num_threads(args.threads)
    n = args.n
    a, b = torch.rand(n, n), torch.rand(n, n)
    torch.mm(a, b)
    times = []
    for _ in range(args.iters):
        t0 = time.perf_counter()
        torch.mm(a, b)
        times.append(time.perf_counter() - t0)
    print(json.dumps({"gflops": 2 * n**3 / median(times) / 1e9}))


# ---------------------------------------------------------------- driver


def median(v):
    v = sorted(v)
    n = len(v)
    return v[n // 2] if n % 2 else 0.5 * (v[n // 2 - 1] + v[n // 2])


def run_rss(cmd: list[str], env=None) -> tuple[dict | list, float]:
    """Runs `cmd` and reads its own peak RSS (ru_maxrss, KiB on Linux) with os.wait4."""
    with open(os.devnull, "w") as devnull:
        outfile = OUT / "stdout.tmp"
        with open(outfile, "w") as fo, open(OUT / "stderr.tmp", "w") as fe:
            proc = subprocess.Popen(cmd, stdout=fo, stderr=fe, env=env, stdin=devnull)
            _, status, usage = os.wait4(proc.pid, 0)
            proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{(OUT / 'stderr.tmp').read_text()}")
    lines = [json.loads(line) for line in outfile.read_text().splitlines() if line.startswith("{")]
    return (lines[0] if len(lines) == 1 else lines), usage.ru_maxrss / 1024


# Seconds between two passes of `--interleave`: at two threads, one after another without a
# pause, the engine's passes took as long as at one thread (64.7 against 65.4 ms, compact, 10
# agents) while the torch and ORT processes' idle threads were still spinning.
PAUSE_S = 0.25


def interleaved(cmds: list[list[str]], n: int, envs=None) -> tuple[list[list[float]], list[float]]:
    """Starts each `--serve` worker of `cmds` in turn (each warms up before the next starts),
    then asks each for one timed pass in turn, `n` times over, so that the three see the same
    stretch of the machine's speed pass by pass. Returns each worker's times (ms) and peak
    RSS (MiB). `envs[i]`, where given, is worker i's environment."""
    procs = []
    envs = envs or [None] * len(cmds)
    try:
        for cmd, env in zip(cmds, envs):
            p = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1, env=env)
            if p.stdout.readline().strip() != "ready":
                raise SystemExit(f"{' '.join(cmd)} did not start")
            procs.append(p)
        times = [[] for _ in procs]
        for _ in range(n):
            for p, t in zip(procs, times):
                p.stdin.write("\n")
                p.stdin.flush()
                t.append(float(p.stdout.readline()))
                # Idle pools of the worker just run (OpenMP's and ORT's threads spin for a
                # while after a pass) would take cores from the next one.
                time.sleep(PAUSE_S)
        rss = []
        for p, cmd in zip(procs, cmds):
            p.stdin.close()
            _, status, usage = os.wait4(p.pid, 0)
            if os.waitstatus_to_exitcode(status) != 0:
                raise SystemExit(f"{' '.join(cmd)} failed")
            rss.append(usage.ru_maxrss / 1024)
        return times, rss
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()


def cfg_of(preset: str) -> dict:
    base = dict(t_obs=8, t_pred=20, grid=64, enc_width=16, dec_widths=(16, 32, 64))
    if preset == "paper":
        base.update(grid=128, enc_width=32)
    return base


def network_flops(preset: str, n: int, p: int) -> float:
    """2 x multiply-adds of every conv, transposed conv and linear layer of one forward."""
    c = cfg_of(preset)
    t, g, C = c["t_obs"], c["grid"], c["enc_width"]
    tf = c["t_pred"] - t
    w0, w1, w2 = c["dec_widths"]

    def conv(cin, cout, k, ho, groups=1):
        return 2 * cin // groups * k * k * cout * ho * ho

    def deconv(cin, cout, hin):
        return 2 * cin * cout * 16 * hin * hin

    def encoder(cin):
        f = conv(cin, C, 3, g // 2)
        f += conv(C, 2 * C, 3, g // 4) + conv(2 * C, 2 * C, 3, g // 4) + conv(C, 2 * C, 1, g // 4)
        f += conv(2 * C, 4 * C, 3, g // 8) + conv(4 * C, 4 * C, 3, g // 8) + conv(2 * C, 4 * C, 1, g // 8)
        return f

    def decoder(cin):
        return deconv(cin, w0, g // 8) + deconv(w0, w1, g // 4) + deconv(w1, w2, g // 2) + conv(w2, tf, 3, g)

    q = g // 4
    knet = 2 * 6 * t * 2 * t * q * q + deconv(2 * t, t // 2, q) + deconv(t // 2, t, 2 * q)
    per_pair = 3 * knet + conv(t, t, 3, g, groups=t) + conv(t, t, 3, g)
    mask = 2 * (conv(t, c["t_pred"], 3, g) + conv(c["t_pred"], tf, 3, g))
    per_target = encoder(t) + decoder(4 * C) + mask + encoder(t) + encoder(tf) + decoder(8 * C)
    return p * per_pair + n * per_target


def torch_levels(env: dict) -> str:
    """What PyTorch runs under `env`, as it reports it: ATen's vector level and oneDNN's ISA line."""
    probe = ("import torch\n"
             "print('aten', torch.backends.cpu.get_cpu_capability())\n"
             "torch.nn.functional.conv2d(torch.zeros(1, 32, 32, 32), torch.zeros(64, 32, 3, 3), padding=1)\n")
    run = subprocess.run([sys.executable, "-c", probe], env=dict(env, ONEDNN_VERBOSE="1"),
                         capture_output=True, text=True)
    lines = (run.stdout + run.stderr).splitlines()
    aten = next((ln.split()[1] for ln in lines if ln.startswith("aten ")), "?")
    isa = next((ln.split("isa:")[1] for ln in lines if "isa:" in ln), "?")
    return f"ATen {aten}, oneDNN {isa}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--agents", type=int, nargs="+", default=[10, 50])
    ap.add_argument("--preset", nargs="+", default=["compact", "paper"], choices=["compact", "paper"])
    ap.add_argument("--iters", type=int, default=7, help="timed runs per target (median quoted)")
    ap.add_argument("--warmup", type=int, default=3,
                    help="untimed passes before the timed ones, the same for all three (default 3)")
    ap.add_argument("--rounds", type=int, default=3,
                    help="rust/torch/ort turns per row (median quoted; ratios taken round by round)")
    ap.add_argument("--interleave", type=int, default=0, metavar="N",
                    help="instead of rounds: the three targets each in one process held open, "
                         "N timed passes each taken in turn (rust, torch, ort, rust, ...); "
                         "the speed-up is the median of the N per-turn ratios")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--isa", nargs="+", default=[None], choices=["avx512", "avx2", "portable"],
                    help="the engine's instruction-set levels (VISIONNET_ISA), a row each; default the CPU's")
    ap.add_argument("--peers-isa", choices=["avx2"],
                    help="limit PyTorch to this level (ONEDNN_MAX_CPU_ISA, MKL_ENABLE_INSTRUCTIONS), for a "
                         "fair AVX2 row on an AVX-512 machine")
    ap.add_argument("--no-build", action="store_true", help="use the already built timing program")
    ap.add_argument("--json", help="also write the rows to this file")
    ap.add_argument("--worker", choices=["torch", "ort", "export", "torch_sgemm"], help=argparse.SUPPRESS)
    ap.add_argument("--weights", help=argparse.SUPPRESS)
    ap.add_argument("--inputs", help=argparse.SUPPRESS)
    ap.add_argument("--onnx", help=argparse.SUPPRESS)
    ap.add_argument("--logits", help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, default=2048, help=argparse.SUPPRESS)
    ap.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    args.warmup = max(1, args.warmup)  # every process warms up at least once
    if args.worker:
        args.threads = args.threads[0]
        {"torch": worker_torch, "ort": worker_ort, "export": worker_export, "torch_sgemm": worker_torch_sgemm}[
            args.worker
        ](args)
        return
    import numpy as np

    OUT.mkdir(parents=True, exist_ok=True)
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    build = ["cargo", "build", "--release", "--quiet", "-p", "visionnet-suite", "--example", "bench_predict"]
    subprocess.run(["true"] if args.no_build else build, cwd=ROOT, check=True)
    # A private copy, so that a rebuild during the run cannot swap the binary under it.
    rust = str(OUT / "bench_predict")
    shutil.copy2(target / "release" / "examples" / "bench_predict", rust)
    me = [sys.executable, str(Path(__file__).resolve())]

    print(f"# {time.strftime('%Y-%m-%d %H:%M')}, {os.cpu_count()} logical CPUs, {cpu_name()}")
    if args.interleave:
        print(f"# rust, torch, ort each in one process per row, {args.warmup} untimed runs, then "
              f"{args.interleave} timed runs each, taken in turn")
    else:
        print(f"# {max(1, args.rounds)} round(s) of rust, torch, ort per row; {args.warmup} untimed and "
              f"{args.iters} timed runs each")
    wu = str(args.warmup)
    peers_env = None
    if args.peers_isa:
        peers_env = dict(os.environ, ONEDNN_MAX_CPU_ISA="AVX2", MKL_ENABLE_INSTRUCTIONS="AVX2",
                         ATEN_CPU_CAPABILITY="avx2")
        print("# PyTorch limited to AVX2 (ONEDNN_MAX_CPU_ISA, MKL_ENABLE_INSTRUCTIONS, ATEN_CPU_CAPABILITY): "
              f"{torch_levels(peers_env)}; ONNX Runtime's MLAS picks its kernels from the CPU and has no such "
              "switch")

    def level_env(isa):
        env = dict(os.environ)
        env.pop("VISIONNET_ISA", None)
        if isa:
            env["VISIONNET_ISA"] = isa
        return env

    peak = {}
    for th in args.threads:
        r, _ = run_rss([rust, "sgemm", str(th), "2048", "5"])
        t, _ = run_rss(me + ["--worker", "torch_sgemm", "--threads", str(th), "--n", "2048", "--iters", "5"])
        peak[th] = max(r["gflops"], t["gflops"])
        print(f"# sgemm 2048^3 at {th} thread(s): engine {r['gflops']:.1f} GFLOP/s, torch.mm {t['gflops']:.1f} GFLOP/s")

    rows = []
    header = (
        "| preset | agents | pairs | threads | level | rust ms | rust scene ms | torch ms | ort ms | "
        "speed-up vs best | rust GFLOP/s | % of sgemm peak | RSS MiB rust / torch / ort | max abs diff vs torch |"
    )
    print()
    print(header)
    print("|" + "---|" * 14)
    for preset in args.preset:
        weights = str(ROOT / "tests" / "fixtures" / f"network_{preset}.weights.safetensors")
        for n in args.agents:
            inputs = str(OUT / f"inputs_{preset}_{n}.safetensors")
            info, _ = run_rss([rust, "prepare", preset, str(n), str(args.seed), inputs])
            onnx = str(OUT / f"visionnet_{preset}_{n}.onnx")
            run_rss(me + ["--worker", "export", "--weights", weights, "--inputs", inputs, "--onnx", onnx])
            flops = network_flops(preset, n, info["pairs"])
            for th in args.threads:
                it = str(args.iters)
                lt, lo = (str(OUT / f"logits_{w}.bin") for w in ("torch", "ort"))
                levels = args.isa
                lrs = [str(OUT / f"logits_rust_{isa or 'cpu'}.bin") for isa in levels]
                envs = [level_env(isa) for isa in levels]
                # Engine runs per level, torch, ORT.
                runs = []
                if args.interleave:
                    cmds = [[rust, "serve", weights, inputs, str(th), wu, lr] for lr in lrs] + [
                        me + ["--worker", "torch", "--serve", "--weights", weights, "--inputs", inputs,
                              "--threads", str(th), "--logits", lt, "--warmup", wu],
                        me + ["--worker", "ort", "--serve", "--onnx", onnx, "--inputs", inputs,
                              "--threads", str(th), "--logits", lo, "--warmup", wu],
                    ]
                    times, rss = interleaved(cmds, args.interleave, envs + [peers_env, peers_env])
                    k = len(levels)
                    for turn in zip(*times):
                        runs.append(([{"median_ms": x} for x in turn[:k]], rss[:k], turn[k], rss[k],
                                     turn[k + 1], rss[k + 1]))
                else:
                    for _ in range(max(1, args.rounds)):
                        rs = [run_rss([rust, "time", weights, inputs, str(th), it, lr, wu], env=env)
                              for lr, env in zip(lrs, envs)]
                        t, t_rss = run_rss(me + ["--worker", "torch", "--weights", weights, "--inputs", inputs,
                                                 "--threads", str(th), "--iters", it, "--logits", lt, "--warmup", wu],
                                           env=peers_env)
                        o, o_rss = run_rss(me + ["--worker", "ort", "--onnx", onnx, "--inputs", inputs,
                                                 "--threads", str(th), "--iters", it, "--logits", lo, "--warmup", wu],
                                           env=peers_env)
                        runs.append(([r for r, _ in rs], [x for _, x in rs], median(t["times_ms"]), t_rss,
                                     median(o["times_ms"]), o_rss))
                ref = np.fromfile(lt, dtype=np.float32)
                d_ort = float(np.abs(np.fromfile(lo, dtype=np.float32) - ref).max())
                t_ms, o_ms = median([x[2] for x in runs]), median([x[4] for x in runs])
                t_rss, o_rss = (max(x[i] for x in runs) for i in (3, 5))
                for li, isa in enumerate(levels):
                    d_rust = float(np.abs(np.fromfile(lrs[li], dtype=np.float32) - ref).max())
                    rust_ms = median([x[0][li]["median_ms"] for x in runs])
                    # `predict_scene` is timed by `bench_predict time` only (not in `--interleave`).
                    scene_ms = None if args.interleave else median([x[0][li]["scene_median_ms"] for x in runs])
                    r_rss = max(x[1][li] for x in runs)
                    ratios = [min(x[2], x[4]) / x[0][li]["median_ms"] for x in runs]
                    speedup = median(ratios)
                    gflops = flops / (rust_ms * 1e-3) / 1e9
                    level = isa or "cpu"
                    row = dict(preset=preset, agents=n, pairs=info["pairs"], threads=th, level=level,
                               rust_ms=rust_ms, rust_scene_ms=scene_ms, torch_ms=t_ms, ort_ms=o_ms,
                               speedup=speedup, rounds=len(runs), gflop=flops / 1e9, gflops=gflops,
                               peak_gflops=peak[th], rss_mib=(r_rss, t_rss, o_rss), diff_rust=d_rust,
                               diff_ort=d_ort, round_speedups=ratios,
                               round_ms=[(x[0][li]["median_ms"], x[2], x[4]) for x in runs])
                    rows.append(row)
                    scene = "-" if scene_ms is None else f"{scene_ms:.1f}"
                    print(
                        f"| {preset} | {n} | {info['pairs']} | {th} | {level} | {rust_ms:.1f} | {scene} | "
                        f"{t_ms:.1f} | {o_ms:.1f} | {row['speedup']:.2f}x | {gflops:.1f} | "
                        f"{100 * gflops / peak[th]:.0f}% | {r_rss:.0f} / {t_rss:.0f} / {o_rss:.0f} | "
                        f"rust {d_rust:.1e}, ort {d_ort:.1e} |",
                        flush=True,
                    )
    print()
    # Each round's figures, so that a median over few rounds can be read with its spread.
    for row in rows:
        what = f"{row['preset']} {row['agents']} agents {row['threads']} thread(s) {row['level']}"
        if args.interleave:
            q = np.percentile(row["round_speedups"], [0, 25, 50, 75, 100])
            print(f"# turns of {what}: speed-up min {q[0]:.2f}x, quartiles {q[1]:.2f}x / {q[2]:.2f}x / "
                  f"{q[3]:.2f}x, max {q[4]:.2f}x")
            continue
        each = ", ".join(f"{s:.2f}x ({r:.1f} / {t:.1f} / {o:.1f})"
                         for s, (r, t, o) in zip(row["round_speedups"], row["round_ms"]))
        print(f"# rounds of {what}, speed-up (rust / torch / ort ms): {each}")
    for th in args.threads:
        r, _ = run_rss([rust, "kernels", str(ROOT / "tests/fixtures/network_compact.weights.safetensors"), "10",
                        str(th), "7"])
        for k in r if isinstance(r, list) else [r]:
            print(f"# kernel {k['kernel']} at {th} thread(s): {k['gflops']:.1f} GFLOP/s "
                  f"({100 * k['gflops'] / peak[th]:.0f}% of the sgemm peak)")
    if args.json:
        Path(args.json).write_text(json.dumps(dict(peak=peak, rows=rows), indent=1))


def cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return shutil.which("uname") or "unknown CPU"


if __name__ == "__main__":
    main()
