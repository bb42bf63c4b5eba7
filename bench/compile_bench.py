"""Compile time and step time of the train step with the blocks unrolled and as a `lax.scan`.

    python bench/compile_bench.py [--sizes ladder-2,torch-ref-d256,moe-100m] [--batch 2]

Per size and form, seconds: tracing and lowering the whole train step (forward + backward + clip +
AdamW, float32, CKS, one device), XLA's compile of it, its first run (the step's buffers and pages
are new) and a later step. Until 2026-12-25 "compile" was the first call less one step, which
counted the first run's extra seconds (5 s at 100m) as compilation.
The scanned form (`model.scan_layers`) compiles one backbone block and one ViT block instead of
`layers` and `vit_depth` of them; `--remat dots` adds activation recomputation to both forms.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from str2_jax.machine import restart_with_malloc_hugepages  # noqa: E402

restart_with_malloc_hugepages()  # as the CLIs run: README, "Training on CPU: huge pages"

import jax  # noqa: E402
from machine import describe  # noqa: E402
from train_bench import train_step_setup  # noqa: E402

from str2_jax.model import sizes, str2  # noqa: E402


def measure(model: str2.ModelConfig, batch_size: int) -> tuple[float, float, float, float]:
    """(trace + lower, compile, first run, a later step) seconds of the train step of `model`."""
    state, step, batch = train_step_setup(model, batch_size)
    mesh = jax.tree.leaves(state)[0].sharding.mesh  # the one-device mesh the state was placed on
    with jax.set_mesh(mesh):
        start = time.perf_counter()
        lowered = step.__wrapped__.lower(state, batch, None)  # the jitted step inside `on_mesh`
        lower_s = time.perf_counter() - start
        start = time.perf_counter()
        compiled = lowered.compile()
        compile_s = time.perf_counter() - start
        runs = []
        for _ in range(2):
            start = time.perf_counter()
            state, scalars = compiled(state, batch, None)
            jax.block_until_ready(scalars)
            runs.append(time.perf_counter() - start)
    return lower_s, compile_s, runs[0], runs[1]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", default="ladder-2,torch-ref-d256,moe-100m")
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--remat", default="none", choices=["none", "dots", "full"])
    a = p.parse_args()
    dev = jax.devices()[0]
    print(describe(f"jax {jax.__version__} on {dev.platform} ({getattr(dev, 'device_kind', '')})"))
    print(f"train step, float32, CKS, batch {a.batch}, remat {a.remat}")
    print("   size              layers  form      lower s  compile s  first run s   step s")
    for name in a.sizes.split(","):
        base = dataclasses.replace(sizes.get(name), remat=a.remat)
        rows = []
        for form, scan in (("unrolled", False), ("scanned", True)):
            lower, c, first, s = measure(dataclasses.replace(base, scan_layers=scan), a.batch)
            rows.append(lower + c)
            print(
                f"   {name:<16} {base.layers:>3}+{base.vit_depth:<3} {form:<9} {lower:7.1f}"
                f" {c:10.1f} {first:12.2f} {s:8.2f}"
            )
        print(f"   {'':<16} lower + compile, scanned / unrolled: {rows[1] / rows[0]:.2f}")


if __name__ == "__main__":
    main()
