"""Faults, injected many times (the suite's tests/test_faults.py injects a few):

    python bench/fault_bench.py [--kills 20] [--cache-kills 5] [--sweep-kills 2] \\
        [--fuzz-per-target 200] [--seed 0] [--disk-full]

1. training: a tiny training SIGKILLed at `--kills` moments drawn from the seed (spread over
   start-up, steps and the asynchronous checkpoint writes every 2 steps), each attempt resuming
   the last; the final checkpoint's every item (parameters, optimizer state, step, the data
   iterator state, meta) is compared bit for bit with an uninterrupted run;
2. the cache build and 3. a 2-point sweep, killed and rerun: compared with uninterrupted ones;
4. the input fuzzer (tests/helpers/fuzz.py) over every reader: outcome counts per target;
5. `--disk-full`: the workdir on a 3 MB tmpfs (needs root to mount): what the run says, and
   whether the last good checkpoint survives and restores.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "helpers"))

import faults  # noqa: E402
import fuzz  # noqa: E402
import numpy as np  # noqa: E402
from machine import describe  # noqa: E402

from str2_jax import config as cfg  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--kills", type=int, default=20)
    p.add_argument("--cache-kills", type=int, default=5)
    p.add_argument("--sweep-kills", type=int, default=2)
    p.add_argument("--fuzz-per-target", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--disk-full", action="store_true")
    a = p.parse_args()
    print(describe())
    rng = np.random.default_rng(a.seed)
    work = Path(tempfile.mkdtemp(prefix="faults-"))
    c = cfg.base()
    c.data.cache_dir, c.data.synthetic_scenarios = str(work / "cache"), 24
    cache = cfg.ensure_data(c)

    # every section draws its delays even when skipped (a count of 0), so the others stay the same
    t = time.perf_counter()
    delays = sorted(rng.uniform(4.0, 20.0, a.kills).round(2).tolist())
    if a.kills:
        diff = faults.train_kills(cache, work / "train", delays, steps=24)
        print(
            f"\n1. training killed {a.kills} times at {delays} s: "
            f"{'no difference' if not diff else diff} ({time.perf_counter() - t:.0f} s)"
        )

    t = time.perf_counter()
    delays = sorted(rng.uniform(1.0, 4.0, a.cache_kills).round(2).tolist())
    if a.cache_kills:
        diff = faults.cache_kills(work / "cache-kills", delays, scenarios=300)
        print(
            f"2. cache build killed {a.cache_kills} times at {delays} s: "
            f"{'same bytes' if not diff else diff} ({time.perf_counter() - t:.0f} s)"
        )

    t = time.perf_counter()
    delays = sorted(rng.uniform(8.0, 30.0, a.sweep_kills).round(2).tolist())
    if a.sweep_kills:
        diff = faults.sweep_kills(cache, work / "sweep", delays)
        print(
            f"3. sweep killed {a.sweep_kills} times at {delays} s: "
            f"{'same results' if not diff else diff} ({time.perf_counter() - t:.0f} s)"
        )

    if a.fuzz_per_target:
        t = time.perf_counter()
        counts, rows = fuzz.run(a.seed, a.fuzz_per_target, work / "fuzz")
        print(f"4. fuzzer: {len(rows)} cases ({time.perf_counter() - t:.0f} s)")
        targets = sorted({k[0] for k in counts})
        print(f"   {'target':<42}" + "".join(f"{o:>15}" for o in fuzz.OUTCOMES))
        for target in targets:
            row = "".join(f"{counts[(target, o)]:>15}" for o in fuzz.OUTCOMES)
            print(f"   {target:<42}" + row)
        for row in rows:
            if row[2] not in ("valid", "error"):
                print("   DEFECT", row)

    if a.disk_full:
        print("5. disk full:", json.dumps(faults.disk_full(cache, work / "tmpfs")))


if __name__ == "__main__":
    main()
