"""The GIL is released around heavy work: while two Python threads each run a predict,
the main thread keeps running Python code, and the two calls overlap in time."""

from __future__ import annotations

import threading
import time

import visionnet_py as vn
from conftest import straight_scene


def test_predict_releases_the_gil() -> None:
    model = vn.Model(threads=1)
    history = straight_scene(10, seed=31)
    model.predict(history)  # warm up
    start = time.perf_counter()
    model.predict(history)
    single = time.perf_counter() - start

    windows: list[tuple[float, float]] = []
    lock = threading.Lock()

    def work() -> None:
        t0 = time.perf_counter()
        model.predict(history)
        t1 = time.perf_counter()
        with lock:
            windows.append((t0, t1))

    threads = [threading.Thread(target=work) for _ in range(2)]
    ticks: list[float] = []
    begin = time.perf_counter()
    for t in threads:
        t.start()
    while any(t.is_alive() for t in threads):
        ticks.append(time.perf_counter())
        time.sleep(0.001)
    for t in threads:
        t.join()
    wall = time.perf_counter() - begin

    (a0, a1), (b0, b1) = windows
    overlap = (max(a0, b0), min(a1, b1))
    assert overlap[0] < overlap[1], f"calls did not overlap: {windows}"
    # With the GIL held inside a call, no Python code could run in the main thread then.
    inside = [t for t in ticks if overlap[0] < t < overlap[1]]
    span = overlap[1] - overlap[0]
    assert len(inside) >= 5, f"{len(inside)} main-thread ticks during {span:.3f} s of overlap"
    durations = (a1 - a0) + (b1 - b0)
    assert wall < 0.9 * durations, f"wall {wall:.3f} s, calls {durations:.3f} s, one {single:.3f} s"


def test_evaluate_releases_the_gil(tmp_path) -> None:
    test = tmp_path / "demo" / "test"
    test.mkdir(parents=True)
    lines = []
    for f in range(60):
        for a in range(4):
            lines.append(f"{f * 10}\t{a}\t{0.4 * f + a}\t{a - 0.1 * f}")
    (test / "walk.txt").write_text("\n".join(lines) + "\n")
    ticks: list[float] = []
    spans: list[tuple[float, float]] = []

    def work() -> None:
        t0 = time.perf_counter()
        vn.evaluate(tmp_path, "demo", stride=4, threads=1)
        spans.append((t0, time.perf_counter()))

    thread = threading.Thread(target=work)
    thread.start()
    while thread.is_alive():
        ticks.append(time.perf_counter())
        time.sleep(0.001)
    thread.join()
    ((t0, t1),) = spans
    assert len([t for t in ticks if t0 < t < t1]) >= 5
