"""The nuPlan cache build in scenarios/s, on logs and a map the tests make (not real nuPlan data).

    python bench/nuplan_bench.py [--logs 4] [--parked 0 60] [--workers 1 2]

Each log is tests/helpers/nuplan_fixture.py's 40 s log with a tag on every 2nd frame of its valid
scene (80 scenarios per log, each 17 s / 171 steps) and `--parked` more tracked vehicles. The
build reads every scenario (SQL, resampling, map crop, validation) and writes it with its raster
draw plan, as `python -m str2_jax.data.cache --source nuplan` does. Real nuPlan scenarios hold
more: ~50-150 tracked objects per frame and a few hundred map elements within 150 m; the
`--parked` rows show how the time grows with the agents, the map part is not measured here.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "helpers"))

import nuplan_fixture as nf

from str2_jax.data import cache


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--logs", type=int, default=4)
    p.add_argument("--parked", type=int, nargs="+", default=[0, 60])
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    a = p.parse_args()
    print(f"machine: {platform.processor() or platform.machine()}, {platform.python_version()}")
    tmp = Path(tempfile.mkdtemp())
    try:
        maps = nf.write_maps(tmp / "maps")
        for parked in a.parked:
            data = tmp / f"data-{parked}"
            for k in range(a.logs):
                nf.write_log(data / f"log{k}.db", log=k + 1, parked=parked, tag_every=2)
            for workers in a.workers:
                out = tmp / f"cache-{parked}-{workers}"
                args = ["--source", "nuplan", "--input", str(data), "--maps", str(maps),
                        "--output", str(out), "--shards", str(a.logs), "--no-progress",
                        "--workers", str(workers), "--scenario-types", "bench",
                        "--timestamp-threshold-s", "0"]  # fmt: skip
                start = time.perf_counter()
                assert cache.main(args) == 0
                seconds = time.perf_counter() - start
                n = json.loads((out / "manifest.json").read_text())["counts"]["scenarios"]
                print(
                    f"{3 + parked:4d} agents, {workers} workers: {n} scenarios in {seconds:6.1f} s = "
                    f"{n / seconds:6.1f} scenarios/s, {1000 * seconds / n:6.1f} s per 1k scenarios"
                )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
