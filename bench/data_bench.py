"""Data-layer throughput on one core: readers, the synthetic world, the cache.

    python bench/data_bench.py [--scenarios 256] [--repeats 3]

Prints scenarios/s of each reader on the real fixtures and of the synthetic world (batched, and one
scenario at a time as the reference in the same run), and the cache's write and read MB/s (raw
record bytes, and decoded Scenarios). Pinned to one core with single-threaded BLAS. Timings are the
best of --repeats runs.
"""

from __future__ import annotations

import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[var] = "1"

import argparse  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from machine import describe  # noqa: E402

from str2_jax.data import cache  # noqa: E402
from str2_jax.data.cache_source import ScenarioCache  # noqa: E402
from str2_jax.data.sources import av2, scenarionet, synthetic  # noqa: E402

REAL = ROOT / "tests/fixtures/real"


def best(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--scenarios", type=int, default=256)
    p.add_argument("--repeats", type=int, default=3)
    a = p.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    print(describe("pinned to 1 core"))
    rows = []

    def report(name, n, seconds, unit="scenarios/s"):
        rows.append((name, n / seconds, unit))
        print(f"{name:<46} {n / seconds:10.1f} {unit}")

    forecasting = sorted((REAL / "argoverse2/forecasting").iterdir())
    sensor = sorted((REAL / "argoverse2/sensor").iterdir())
    nus = scenarionet.find_inputs(REAL / "nuscenes-mini-scenarionet")
    for name, paths, reader in (
        ("reader av2 forecasting (110 steps)", forecasting, av2.read),
        ("reader av2 sensor log (155 steps)", sensor, av2.read),
        ("reader scenarionet nuScenes (~200 steps)", nus, scenarionet.read),
    ):
        reps = max(1, 20 // len(paths))
        report(
            name,
            reps * len(paths),
            best(
                lambda r=reader, ps=paths, k=reps: [r(x) for _ in range(k) for x in ps], a.repeats
            ),
        )

    n = a.scenarios
    seeds = [synthetic.scenario_seed(0, k) for k in range(n)]
    t_batch = best(
        lambda: [synthetic.generate_batch(seeds[i : i + 64]) for i in range(0, n, 64)], a.repeats
    )
    report("synthetic world, 20 s scenarios, batches of 64", n, t_batch)
    n_single = min(n, 64)
    t_single = best(lambda: [synthetic.generate(s) for s in seeds[:n_single]], a.repeats)
    report("synthetic world, one scenario at a time (ref)", n_single, t_single)
    print(
        f"{'  ratio batched / one at a time':<46} {(n / t_batch) / (n_single / t_single):10.2f} x"
    )

    scenarios = [s for i in range(0, n, 64) for s in synthetic.generate_batch(seeds[i : i + 64])]
    raw_bytes = sum(len(s.to_bytes()) for s in scenarios)
    tmp = Path(tempfile.mkdtemp())
    try:
        settings = cache.Settings("synthetic", None, n, 0, 8, 0.1, "raise")
        names = [f"synthetic-0-{k}" for k in range(n)]

        def write():
            work = tmp / "w"
            shutil.rmtree(work, ignore_errors=True)
            work.mkdir()
            cache.write_shard(work / "s.array_record", zip(names, scenarios, strict=True), settings)

        t_write = best(write, a.repeats)
        print(
            f"{'cache write (serialize + zstd + summary)':<46} {raw_bytes / t_write / 1e6:10.1f} MB/s"
        )
        cache.build(settings, tmp / "c", progress=False)
        c = ScenarioCache(tmp / "c")
        on_disk = c.manifest["bytes"]
        t_raw = best(lambda: [c.raw(k) for k in range(len(c))], a.repeats)
        t_dec = best(lambda: [c.scenario(k) for k in range(len(c))], a.repeats)
        print(f"{'cache read, raw records':<46} {raw_bytes / t_raw / 1e6:10.1f} MB/s")
        print(
            f"{'cache read, decoded + validated Scenarios':<46} {raw_bytes / t_dec / 1e6:10.1f} MB/s ({len(c) / t_dec:.0f} scenarios/s)"
        )
        print(
            f"{'bytes per scenario: record / on disk':<46} {raw_bytes / n / 1e3:10.1f} kB / {on_disk / n / 1e3:.1f} kB"
        )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
