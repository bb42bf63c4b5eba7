"""Rasterizer and input-pipeline throughput.

    python bench/raster_bench.py [--repeats 3] [--batches 12]

1. Per sample, on one pinned core (OpenCV single-threaded): the fast rasterizer drawing only (the
   unpacked channels, what the original STR2 returns), drawing and bit-packing (what the pipeline
   ships; plan from the cache), the whole sample (+ ego features), and the straightforward reference
   (raster_reference.py: one OpenCV call per element into each of the 4 x 34 frame images), on
   synthetic scenes and on the real logs of tests/fixtures/real; the ratio is measured in this run.
2. Host-to-device bytes per sample: packed distinct channels vs the reference's bool frame images.
3. Pipeline samples/s from a synthetic cache with 0, 1 and 2 grain workers (after a warm-up that
   starts the workers), batch 8.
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

import cv2  # noqa: E402
from machine import describe  # noqa: E402

from str2_jax.data import cache, pipeline, raster  # noqa: E402
from str2_jax.data.sample import make_sample  # noqa: E402
from str2_jax.data.sources import av2, scenarionet, synthetic  # noqa: E402
from str2_jax.reference.raster import rasterize_frames  # noqa: E402

REAL = ROOT / "tests/fixtures/real"


def best_per_item(fn, items, repeats: int) -> float:
    """Best over `repeats` of the mean seconds per item."""
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        for it in items:
            fn(*it)
        times.append((time.perf_counter() - t) / len(items))
    return min(times)


def scenes():
    yield (
        "synthetic (32 scenes)",
        [synthetic.generate(synthetic.scenario_seed(0, k)) for k in range(32)],
    )
    yield (
        "av2 forecasting",
        [av2.read(p) for p in sorted((REAL / "argoverse2/forecasting").iterdir())],
    )
    yield "av2 sensor log", [av2.read(p) for p in sorted((REAL / "argoverse2/sensor").iterdir())]
    yield (
        "nuscenes (scenarionet)",
        [scenarionet.read(p) for p in scenarionet.find_inputs(REAL / "nuscenes-mini-scenarionet")],
    )


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--batches", type=int, default=12)
    a = p.parse_args()
    print(describe(f"OpenCV {cv2.__version__}"))

    all_cores = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(all_cores)})
    cv2.setNumThreads(0)
    print(
        "\n1. per sample, one core (ms)            draw only   draw + pack   whole sample   reference   ref / (draw + pack)"
    )
    rasterizer = raster.Rasterizer()
    for name, group in scenes():
        windows = [
            (s, t0, raster.prepare_map(s)) for s in group for t0 in range(20, s.num_steps - 80, 10)
        ]
        reference_windows = windows[:: max(1, len(windows) // 8)]  # the reference is slow: a subset
        t_draw = best_per_item(
            lambda s, t0, plan: rasterizer.draw(s, t0, prepared=plan), windows, a.repeats
        )
        t_fast = best_per_item(
            lambda s, t0, plan: rasterizer(s, t0, prepared=plan), windows, a.repeats
        )
        t_sample = best_per_item(
            lambda s, t0, plan: make_sample(s, t0, prepared=plan, rasterizer=rasterizer),
            windows,
            a.repeats,
        )
        t_fast_sub = best_per_item(
            lambda s, t0, plan: rasterizer(s, t0, prepared=plan), reference_windows, a.repeats
        )
        t_ref = best_per_item(lambda s, t0, plan: rasterize_frames(s, t0), reference_windows, 1)
        print(
            f"   {name:<34} {t_draw * 1e3:9.2f} {t_fast * 1e3:13.2f} {t_sample * 1e3:14.2f}"
            f" {t_ref * 1e3:11.1f} {t_ref / t_fast_sub:12.1f}x"
        )
    os.sched_setaffinity(0, all_cores)

    s = synthetic.generate(1)
    smp = make_sample(s, 60)
    ours = sum(v.nbytes for v in smp.values())
    ref_bytes = (
        rasterize_frames(s, 60).astype(bool).nbytes + smp["ego_past"].nbytes + smp["target"].nbytes
    )
    print("\n2. host-to-device bytes per sample")
    print(f"   ours (packed distinct channels + features)  {ours:>12,d}")
    print(
        f"   reference (bool 2 x 4 x 34 frame images)    {ref_bytes:>12,d}   ratio {ref_bytes / ours:.1f}x"
    )
    print(
        f"   the original STR2 (reported)                   5,800,000   ratio {5.8e6 / ours:.1f}x"
    )

    tmp = Path(tempfile.mkdtemp())
    try:
        cache.build(
            cache.Settings("synthetic", None, 96, 0, 4, 0.1, "raise"), tmp / "c", progress=False
        )
        print("\n3. pipeline, synthetic cache, batch 8 (samples/s)")
        for workers in (0, 1, 2):
            cfg = pipeline.PipelineConfig(str(tmp / "c"), batch_size=8, seed=0, workers=workers)
            it = iter(pipeline.make_dataset(cfg, 0, 1))
            for _ in range(3):  # warm-up: worker start, first reads
                next(it)
            t = time.perf_counter()
            for _ in range(a.batches):
                next(it)
            rate = a.batches * 8 / (time.perf_counter() - t)
            it.close()
            print(f"   {workers} workers {rate:10.1f}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
