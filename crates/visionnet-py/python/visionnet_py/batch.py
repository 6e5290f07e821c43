"""Batch prediction and evaluation over a corpus of tracks files, on Ray Data.

::

    python -m visionnet_py.batch predict INPUT... --out DIR [--weights W] [--modes K]
        [--address ADDR] [--workers N] [--threads-per-worker T]
    python -m visionnet_py.batch evaluate INPUT... --out DIR [same options, --stride S]

Each INPUT is a folder (searched recursively; hidden files skipped) or a tracks file in any
format ``visionnet predict`` reads. Each file is one unit of work. A pool of Ray actors (Ray
Data ``map_batches`` with a callable class) loads one :class:`visionnet_py.Model` per worker
and reuses it for every file it is given.

``predict`` writes ``DIR/predictions/<key>.parquet``, one file per input file, each row one
agent at one predicted step (``file, frame, agent_id, x, y``, and ``mode, probability`` with
``--modes``): the same prediction as ``visionnet predict FILE`` (the last 8 frames observed).
``evaluate`` scores every file under the Social-GAN window protocol of ``visionnet eval``
and writes ``DIR/metrics.parquet`` (one row per file, then the targets-weighted ``all``: the
keys of ``visionnet eval --json``, best of ``--modes K`` in ``min_ade``/``min_fde``), and
prints the table. Both write ``DIR/errors.parquet`` (``file, error``: the reader's message,
``FILE:LINE: ...``) and exit with status 1 when some file failed, 2 on bad usage.

Each per-file output is written to a hidden temporary file and renamed over its final name, so
a worker that dies (Ray restarts it and reruns the file) or a rerun into the same ``DIR`` never
leaves a file's rows twice or half-written; the outputs of files no longer among the inputs
are removed at the end of a run, so ``DIR/predictions`` holds exactly this run's rows.

Ray, pyarrow and tqdm are the ``ray`` extra of the package (``pip install
"visionnet-py[ray]"``); ``import visionnet_py`` does not import them.
"""

from __future__ import annotations

import argparse
import hashlib
import math
import os
import sys
import tempfile
import time
import warnings
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

PREDICTIONS = "predictions"
#: The per-file metrics of ``visionnet eval --json``: counts, then floats (NaN where the
#: engine gives none).
COUNT_COLUMNS = ("windows", "targets")
FLOAT_COLUMNS = ("ade", "fde", "mse", "min_ade", "min_fde", "nll", "nll_outside", "col_pred",
                 "col_gt")
METRIC_COLUMNS = COUNT_COLUMNS + FLOAT_COLUMNS


# --- inputs ---------------------------------------------------------------------------------


def find_inputs(inputs: list[str]) -> list[str]:
    """The tracks files of `inputs` (folders searched recursively, hidden entries skipped),
    in the order given, each folder's files sorted; a file named twice counts once."""
    found: list[str] = []
    for item in inputs:
        path = Path(item)
        if path.is_dir():
            files = sorted(
                p
                for p in path.rglob("*")
                if p.is_file()
                and not any(part.startswith(".") for part in p.relative_to(path).parts)
            )
            found.extend(str(p) for p in files)
        elif path.exists():
            found.append(str(path))
        else:
            raise FileNotFoundError(f"{item}: no such file or folder")
    return list(dict.fromkeys(found))


def output_key(file: str) -> str:
    """The stem of a file's output: its name and a hash of its path as given, so that two
    files of the same name in different folders do not share an output."""
    digest = hashlib.sha1(file.encode("utf-8", "surrogateescape")).hexdigest()[:12]
    name = "".join(c if c.isalnum() or c in "-_" else "_" for c in Path(file).name)
    return f"{name}-{digest}"


# --- one file -------------------------------------------------------------------------------


def most_common_step(frames: np.ndarray) -> int:
    """The most common difference of consecutive ids, ties to the smaller (1 for fewer than
    two ids), as ``visionnet predict`` continues the frame ids."""
    steps = Counter(int(d) for d in np.diff(frames))
    if not steps:
        return 1
    return max(steps.items(), key=lambda kv: (kv[1], -kv[0]))[0]


def observation(tracks: Any, t_obs: int, default_width: float) -> dict[str, Any]:
    """What ``visionnet predict`` observes of a file: the last `t_obs` unique frames and every
    agent seen in all of them (in id order), with its width in the last of them."""
    frames = np.asarray(tracks.frames)
    name = tracks.name
    if len(frames) < t_obs:
        raise ValueError(f"{name}: {len(frames)} unique frame(s) up to the end, {t_obs} needed")
    observed = frames[-t_obs:]
    frame = np.asarray(tracks.frame)
    # Rows are sorted by (frame, agent): the observed frames are the last rows.
    first = int(np.searchsorted(frame, observed[0], side="left"))
    ids = [str(a) for a in np.asarray(tracks.agent_id)[first:]]
    xs = np.asarray(tracks.x)[first:]
    ys = np.asarray(tracks.y)[first:]
    width = np.where(tracks.has_width, tracks.width, default_width)[first:]
    step_of = {int(f): k for k, f in enumerate(observed)}
    seen: dict[str, int] = Counter(ids)
    last = [i for i, f in enumerate(frame[first:]) if f == observed[-1]]
    agents = [ids[i] for i in last if seen[ids[i]] == t_obs]
    if not agents:
        raise ValueError(
            f"{name}: no agent is seen in all {t_obs} frames {observed[0]}..={observed[-1]}"
        )
    row_of = {a: k for k, a in enumerate(agents)}
    history = np.zeros((len(agents), t_obs, 2))
    widths = np.zeros(len(agents))
    for i, agent in enumerate(ids):
        k = row_of.get(agent)
        if k is None:
            continue
        s = step_of[int(frame[first + i])]
        history[k, s] = (xs[i], ys[i])
        if s == t_obs - 1:
            widths[k] = width[i]
    return {"frames": observed, "agents": agents, "history": history, "widths": widths}


def predict_file(model: Any, path: str, modes: int | None = None) -> dict[str, np.ndarray]:
    """The rows of ``visionnet predict PATH`` as columns: step by step, agents in id order
    within a step (and modes in order within an agent, with `modes`)."""
    import visionnet_py as vn

    config = model.config
    tracks = vn.read_tracks(path)
    obs = observation(tracks, int(config["t_obs"]), float(config["width"]))
    last, step = int(obs["frames"][-1]), most_common_step(obs["frames"])
    if modes is None:
        positions = np.asarray(model.predict(obs["history"], obs["widths"]))  # [N, T, 2]
        positions = positions[:, None]  # [N, 1, T, 2]
        probability = None
    else:
        # The K futures of every agent and their probabilities: [N, K, T, 2], [N, K].
        positions, probability = model.predict(obs["history"], obs["widths"], modes=modes)
        positions, probability = np.asarray(positions), np.asarray(probability)
    n, k, t, _ = positions.shape
    agents = np.asarray(obs["agents"], dtype=object)
    # order: step, agent, mode
    columns = {
        "file": np.full(n * k * t, path, dtype=object),
        "frame": np.repeat(last + step * np.arange(1, t + 1, dtype=np.int64), n * k),
        "agent_id": np.tile(np.repeat(agents, k), t),
        "x": positions[..., 0].transpose(2, 0, 1).reshape(-1),
        "y": positions[..., 1].transpose(2, 0, 1).reshape(-1),
    }
    if probability is not None:
        # Numbered from 1, as `visionnet predict --modes K` numbers them.
        columns["mode"] = np.tile(np.arange(1, k + 1, dtype=np.int32), n * t)
        columns["probability"] = np.tile(probability.reshape(-1), t)
    return columns


def evaluate_file(model: Any, path: str, stride: int = 1, modes: int | None = None
                  ) -> dict[str, Any]:
    """The metrics of `model` on one file (:data:`METRIC_COLUMNS`; best of `modes`), by the
    engine's own evaluation (the numbers of ``visionnet eval`` for a split holding this file
    alone)."""
    import visionnet_py as vn

    vn.read_tracks(path)  # a malformed file is reported with its own path and line
    with tempfile.TemporaryDirectory(prefix="visionnet-batch-") as tmp:
        split = Path(tmp) / "corpus" / "test"
        split.mkdir(parents=True)
        os.symlink(os.path.abspath(path), split / Path(path).name)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "trained on part of ...": not per file here
            report = model.evaluate(data_dir=tmp, fold="corpus", split="test", stride=stride,
                                    modes=modes or 1)
    row = report["files"][0]
    return {key: math.nan if row[key] is None else row[key] for key in METRIC_COLUMNS}


def _write_atomic(table: Any, path: Path) -> None:
    import pyarrow.parquet as pq

    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    pq.write_table(table, tmp)
    os.replace(tmp, path)


class FileWorker:
    """A Ray Data batch function: one model per worker, one tracks file per row."""

    def __init__(self, task: str, out: str, weights: str | None, threads: int,
                 modes: int | None, stride: int):
        import visionnet_py as vn

        self.model = vn.Model(weights, threads=threads)
        self.task, self.out, self.modes, self.stride = task, Path(out), modes, stride

    def one(self, path: str) -> dict[str, Any]:
        import pyarrow as pa

        start = time.perf_counter()
        summary: dict[str, Any] = {"file": path, "error": "", "rows": 0}
        summary.update({key: math.nan for key in METRIC_COLUMNS})
        target = self.out / PREDICTIONS / f"{output_key(path)}.parquet"
        try:
            if self.task == "predict":
                columns = predict_file(self.model, path, self.modes)
                table = pa.table({
                    name: pa.array(v, type=pa.string() if name in ("file", "agent_id") else None)
                    for name, v in columns.items()
                })
                _write_atomic(table, target)
                summary["rows"] = table.num_rows
            else:
                summary.update(evaluate_file(self.model, path, self.stride, self.modes))
        except (ValueError, OSError) as e:
            message = str(e)
            summary["error"] = message if path in message else f"{path}: {message}"
            target.unlink(missing_ok=True)  # no rows from an earlier run of a now-bad file
        summary["seconds"] = time.perf_counter() - start
        return summary

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        rows = [self.one(str(p)) for p in batch["file"]]
        return {key: np.array([r[key] for r in rows]) for key in rows[0]}


# --- the job --------------------------------------------------------------------------------


def _progress(total: int):
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is in the ray extra
        return None
    return tqdm(total=total, unit="file", file=sys.stderr, dynamic_ncols=True)


def _connect(address: str | None) -> None:
    import ray

    if ray.is_initialized():
        return
    if address:
        ray.init(address=address, log_to_driver=False)
    else:
        ray.init(include_dashboard=False, log_to_driver=False)  # sized to this machine


def overall(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The targets-weighted metrics of several files: every one is a mean over targets, or
    over their steps or cells (ADE, MSE, NLL), and every target has the same number of those."""
    targets = sum(int(r["targets"]) for r in rows)
    out = {"file": "all", "windows": sum(int(r["windows"]) for r in rows), "targets": targets}
    for key in FLOAT_COLUMNS:
        total = sum(float(r[key]) * int(r["targets"]) for r in rows)
        out[key] = total / max(targets, 1)
    return out


def run(task: str, files: list[str], out: Path, weights: str | None = None,
        modes: int | None = None, address: str | None = None, workers: int | None = None,
        threads: int = 1, stride: int = 1, progress: bool = True,
        worker: type = FileWorker) -> dict[str, Any]:
    """Runs `task` (``predict`` or ``evaluate``) over `files` on Ray and writes `out`.

    Returns ``{"files": [per-file summary], "errors": [(file, message)], "seconds": the job's
    time after Ray's start-up, "workers": N, "overall": {...}}`` (``overall`` for
    ``evaluate``). `worker` is the batch class (a subclass of :class:`FileWorker`, for
    tests)."""
    try:
        import pyarrow as pa
        import ray
        import ray.data
    except ImportError as e:
        raise ImportError(f"{e.name or e}: not installed; batch jobs need the ray extra "
                          "(pip install 'visionnet-py[ray]': ray[data], pyarrow, tqdm)") from e

    import visionnet_py as vn

    vn.Model(weights, threads=1)  # a bad weights file fails here, once, with its message
    out.mkdir(parents=True, exist_ok=True)
    if task == "predict":
        (out / PREDICTIONS).mkdir(exist_ok=True)
    _connect(address)
    ctx = ray.data.DataContext.get_current()
    ctx.enable_progress_bars = False
    if workers is None:
        cpus = int(ray.cluster_resources().get("CPU", 1))
        workers = max(1, min(len(files), cpus // max(threads, 1)))
    ds = ray.data.from_items([{"file": f} for f in files], override_num_blocks=len(files))
    ds = ds.map_batches(
        worker,
        batch_size=1,
        batch_format="numpy",
        compute=ray.data.ActorPoolStrategy(size=workers),
        num_cpus=threads,
        fn_constructor_kwargs={
            "task": task, "out": str(out.resolve()), "weights": weights, "threads": threads,
            "modes": modes, "stride": stride,
        },
    )
    bar = _progress(len(files)) if progress else None
    t0 = time.perf_counter()
    summaries: dict[str, dict[str, Any]] = {}
    for row in ds.iter_rows():
        summaries[str(row["file"])] = {k: (v.item() if hasattr(v, "item") else v)
                                       for k, v in row.items()}
        if bar is not None:
            bar.update(1)
    seconds = time.perf_counter() - t0
    if bar is not None:
        bar.close()
    ordered = [summaries[f] for f in files]
    errors = [(r["file"], r["error"]) for r in ordered if r["error"]]
    _write_atomic(pa.table({"file": pa.array([e[0] for e in errors], pa.string()),
                            "error": pa.array([e[1] for e in errors], pa.string())}),
                  out / "errors.parquet")
    result: dict[str, Any] = {"files": ordered, "errors": errors, "seconds": seconds,
                              "workers": workers}
    if task == "predict":
        keep = {f"{output_key(f)}.parquet" for f in files}
        for stale in (out / PREDICTIONS).iterdir():
            if stale.name not in keep:
                stale.unlink()
    else:
        good = [r for r in ordered if not r["error"]]
        result["overall"] = overall(good)
        rows = [*({k: r[k] for k in ("file", *METRIC_COLUMNS)} for r in good), result["overall"]]
        _write_atomic(pa.table({
            "file": pa.array([r["file"] for r in rows], pa.string()),
            "windows": pa.array([int(r["windows"]) for r in rows], pa.int64()),
            "targets": pa.array([int(r["targets"]) for r in rows], pa.int64()),
            **{k: pa.array([float(r[k]) for r in rows], pa.float64()) for k in FLOAT_COLUMNS},
        }), out / "metrics.parquet")
    return result


def format_metrics(result: dict[str, Any]) -> str:
    """The table ``evaluate`` prints: one line per file, then ``all`` (the columns of
    ``visionnet eval``'s table; collision rates in percent)."""
    rows = [r for r in result["files"] if not r["error"]] + [result["overall"]]
    width = max([4, *(len(str(r["file"])) for r in rows)])

    def cell(r: dict[str, Any], key: str, fmt: str, scale: float = 1.0) -> str:
        v = float(r[key])
        return "-" if math.isnan(v) else format(v * scale, fmt)

    columns = [("ADE", "ade", ".4f", 1.0), ("FDE", "fde", ".4f", 1.0),
               ("minADE", "min_ade", ".4f", 1.0), ("minFDE", "min_fde", ".4f", 1.0),
               ("NLL", "nll", ".3f", 1.0), ("Col-I%", "col_pred", ".2f", 100.0),
               ("Col-II%", "col_gt", ".2f", 100.0), ("MSE", "mse", ".6f", 1.0)]
    lines = [f"{'file':<{width}}  {'windows':>7}  {'targets':>7}  "
             + "  ".join(f"{name:>8}" for name, *_ in columns)]
    for r in rows:
        lines.append(f"{r['file']:<{width}}  {int(r['windows']):>7}  {int(r['targets']):>7}  "
                     + "  ".join(f"{cell(r, key, fmt, scale):>8}"
                                 for _, key, fmt, scale in columns))
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m visionnet_py.batch", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="task", required=True)
    for task in ("predict", "evaluate"):
        p = sub.add_parser(task)
        p.add_argument("inputs", nargs="+", metavar="INPUT", help="tracks files or folders")
        p.add_argument("--out", type=Path, required=True, help="output folder")
        p.add_argument("--weights", default=None, help="weights file (default: built-in)")
        p.add_argument("--address", default=None,
                       help="Ray cluster to join (auto, ray://HOST:PORT); default: a local one")
        p.add_argument("--workers", type=int, default=None,
                       help="model workers (default: the cluster's CPUs / threads per worker)")
        p.add_argument("--threads-per-worker", type=int, default=1, dest="threads")
        p.add_argument("--no-progress", action="store_true", help="no progress bar")
        if task == "predict":
            p.add_argument("--modes", type=int, default=None,
                           help="K futures per agent, each with a probability (docs/modes.md)")
        else:
            p.add_argument("--modes", type=int, default=None,
                           help="min_ade / min_fde over K futures per target (docs/modes.md)")
            p.add_argument("--stride", type=int, default=1, help="frames between windows")
    args = ap.parse_args(argv)
    for name in ("workers", "threads", "modes", "stride"):
        value = getattr(args, name, None)
        if value is not None and value < 1:
            ap.error(f"--{name.replace('threads', 'threads-per-worker')}: must be at least 1")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        files = find_inputs(args.inputs)
        if not files:
            raise FileNotFoundError(f"{', '.join(args.inputs)}: no tracks files")
        result = run(args.task, files, args.out, weights=args.weights,
                     modes=getattr(args, "modes", None), address=args.address,
                     workers=args.workers, threads=args.threads,
                     stride=getattr(args, "stride", 1), progress=not args.no_progress)
    except (OSError, ValueError, ImportError) as e:
        print(f"visionnet_py.batch: error: {e}", file=sys.stderr)
        return 2
    if args.task == "evaluate":
        print(format_metrics(result))
    else:
        rows = sum(int(r["rows"]) for r in result["files"])
        print(f"{len(files) - len(result['errors'])} of {len(files)} file(s) predicted, "
              f"{rows} row(s) in {args.out / PREDICTIONS}")
    print(f"{len(files)} file(s) in {result['seconds']:.1f} s "
          f"({len(files) / max(result['seconds'], 1e-9):.1f} files/s) on {result['workers']} "
          f"worker(s) of {args.threads} thread(s)", file=sys.stderr)
    for _file, message in result["errors"]:
        print(f"visionnet_py.batch: failed: {message}", file=sys.stderr)
    if result["errors"]:
        print(f"{len(result['errors'])} file(s) failed (listed in {args.out / 'errors.parquet'})",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    # Run as visionnet_py.batch, not __main__, so that Ray workers import the worker class.
    from visionnet_py.batch import main as _main

    sys.exit(_main())
