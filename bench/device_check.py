"""The prepared accelerator check (issue 17): one command, at most about 8 minutes on one GPU,
JSON into `--out` (default: $OUT, else bench/device_check_out/).

    python bench/device_check.py [--out DIR] [--budget-s 420] [--dry-run]

Sections, each skipped (and said so in the JSON) once the budget is spent:
1. `train_step`: the whole train step (fwd + bwd + clip + AdamW, donated state) of ladder-2,
   torch-ref-d256 and the 100m paper backbone in bf16 compute (parameters and optimizer state f32):
   samples/s, tokens/s, model FLOP/s, MFU against the chip's dense bf16 peak, and the first call's
   time (compile + one step) beside the steady step time.
2. `moe`: the 100m step with `capacity` (cf 1.25) against dropless `ragged`.
3. `attention`: the 100m step with `attention_impl="cudnn"` (flash attention through
   jax.nn.dot_product_attention) against XLA's; an implementation the backend lacks is recorded as
   unavailable, with its error.
4. `pipeline`: the grain pipeline (synthetic cache, rasterizing on the fly) with 0 workers and with
   one per host core, against the samples/s the fastest step above consumes.
5. `largest_batch`: doubling the batch of the 100m and 800m backbones (one GPU: the FSDP axis is 1)
   until the step runs out of memory.

`--dry-run` runs every section on this CPU with tiny budgets, so the script stands ready for a GPU:
DRY_MODEL (ladder-00 on 32 px images, 4 patches a canvas) in place of each size, run once; batch 2;
one step; 2 pipeline batches; batches up to 4. `tests/test_device_check.py` runs it. With ladder-0 at
224 px it took 4 min on the 2-core CPU, nearly all of it the 7 compiles of the step; the figures of
a dry run measure the plumbing, not the model.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import jax  # noqa: E402
from machine import describe  # noqa: E402
from train_bench import peak, pipeline_rate  # noqa: E402

from str2_jax import config as cfg  # noqa: E402
from str2_jax import optim, parallel, train  # noqa: E402
from str2_jax.data import cache  # noqa: E402
from str2_jax.model import counting, sizes, str2  # noqa: E402

SIZES = ("ladder-2", "torch-ref-d256", "moe-100m")
BATCH = {"ladder-2": 64, "torch-ref-d256": 64, "moe-100m": 32, "moe-800m": 8}


def out_of_memory(e: BaseException) -> bool:
    return "RESOURCE_EXHAUSTED" in str(e) or "out of memory" in str(e).lower()


def step_figures(model: str2.ModelConfig, batch_size: int, steps: int) -> dict:
    """One train step of `model` at `batch_size` on one device: first-call and steady times."""
    opt = cfg.base().optimizer
    tx = optim.make(opt, 1000)
    mesh = parallel.make_mesh(parallel.MeshConfig(), devices=jax.devices()[:1])
    holder = {"state": train.init_state(model, tx, 0, mesh)}
    step = train.make_train_step(model, tx, optim.schedule(opt, 1000), mesh)
    batch = str2.example_batch(model, batch_size)

    def one() -> None:
        holder["state"], scalars = step(holder["state"], batch, None)
        jax.block_until_ready(scalars["total"])

    t = time.perf_counter()
    one()
    first = time.perf_counter() - t
    best = float("inf")
    for _ in range(steps):
        t = time.perf_counter()
        one()
        best = min(best, time.perf_counter() - t)
    rate = batch_size / best
    flops = rate * counting.flops_per_sample(model)["forward_backward"]
    pk = peak(jax.devices()[0])
    del holder["state"]
    return {
        "batch": batch_size,
        "params": counting.counts(model)["total"],
        "first_call_s": round(first, 3),
        "step_s": round(best, 5),
        "samples_per_s": round(rate, 2),
        "tokens_per_s": round(rate * model.seq_len, 1),
        "model_tflops_per_s": round(flops / 1e12, 4),
        "mfu": round(flops / pk, 4) if pk else None,
    }


_TIMED: dict[tuple, dict] = {}  # (model, batch) -> figures: a config two sections share runs once


def guarded(fn, *args) -> dict:
    """fn's figures, or what stopped it (out of memory, an implementation the backend lacks). A
    step_figures call for a (model, batch) already timed returns those figures (the 100m default of
    `train_step` is the XLA row of `attention`; in a dry run more sections coincide)."""
    key = (fn, *args[:2]) if fn is step_figures else None
    if key in _TIMED:
        return _TIMED[key]
    try:
        figures = fn(*args)
        if key is not None:
            _TIMED[key] = figures
        return figures
    except Exception as e:  # recorded, not raised: the other sections still run
        kind = "out_of_memory" if out_of_memory(e) else "unavailable"
        return {kind: f"{type(e).__name__}: {str(e).splitlines()[0][:300]}"}
    finally:
        jax.clear_caches()


def largest_batch(model: str2.ModelConfig, start: int, cap: int, deadline: float) -> dict:
    """Doubles the batch from `start` while a step fits (and time is left): the largest that ran."""
    ok, tried, b = None, [], start
    while b <= cap and time.perf_counter() < deadline:
        r = guarded(step_figures, model, b, 1)
        tried.append({"batch": b, **({"ok": True} if "step_s" in r else r)})
        if "step_s" not in r:
            break
        ok, b = b, b * 2
    return {"largest": ok, "tried": tried}


DRY_MODEL = dataclasses.replace(sizes.get("ladder-00"), image=32)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--out", default=os.environ.get("OUT") or str(ROOT / "bench/device_check_out"))
    p.add_argument("--budget-s", type=float, default=420.0)
    p.add_argument("--dry-run", action="store_true", help="tiny budgets on this CPU (the tests)")
    p.add_argument("--dtype", default="bfloat16", help="compute dtype")
    a = p.parse_args()
    t0 = time.perf_counter()
    deadline = t0 + a.budget_s
    dev = jax.devices()[0]
    dry = a.dry_run
    steps = 1 if dry else 5
    dtype = a.dtype

    def size(name: str, **kw) -> str2.ModelConfig:
        base = DRY_MODEL if dry else sizes.get(name)
        return dataclasses.replace(base, dtype=dtype, **kw)

    def batch_of(name: str) -> int:
        return 2 if dry else BATCH[name]

    report: dict = {
        "machine": describe(f"jax {jax.__version__}"),
        "device": f"{dev.platform} {getattr(dev, 'device_kind', '')}",
        "dry_run": dry,
        "dtype": dtype,
    }

    out = Path(a.out)

    def write() -> None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "device_check.json").write_text(json.dumps(report, indent=1) + "\n")

    def section(name: str, fn) -> None:
        if time.perf_counter() > deadline:
            report[name] = {"skipped": f"the {a.budget_s:.0f} s budget was spent"}
        else:
            report[name] = fn()
        report[name + "_elapsed_s"] = round(time.perf_counter() - t0, 1)
        print(f"{name}: {json.dumps(report[name])}", flush=True)
        write()  # after every section: a run stopped at its time limit keeps what it measured

    section(
        "train_step",
        lambda: {
            n: guarded(step_figures, size(n), batch_of(n), steps)
            for n in (SIZES[:1] if dry else SIZES)
        },
    )
    section(
        "moe",
        lambda: {
            s: guarded(step_figures, size("moe-100m", moe_strategy=s), batch_of("moe-100m"), steps)
            for s in ("ragged", "capacity")
        },
    )
    section(
        "attention",
        lambda: {
            impl or "xla": guarded(
                step_figures, size("moe-100m", attention_impl=impl), batch_of("moe-100m"), steps
            )
            for impl in (None, "cudnn")
        },
    )

    def pipeline_section() -> dict:
        with tempfile.TemporaryDirectory() as tmp:
            settings = cache.Settings("synthetic", None, 8 if dry else 64, 0, 2, 0.1, "raise")
            cache.build(settings, Path(tmp) / "c", progress=False)
            batches = 2 if dry else 40
            workers = 0 if dry else min(16, os.cpu_count() or 1)
            rates = {w: pipeline_rate(batches, w, str(Path(tmp) / "c")) for w in {0, workers}}
        consumed = [
            r["samples_per_s"] for r in report["train_step"].values() if "samples_per_s" in r
        ]
        return {
            "samples_per_s_by_workers": {str(w): round(r, 1) for w, r in rates.items()},
            "fastest_step_consumes_samples_per_s": max(consumed) if consumed else None,
        }

    section("pipeline", pipeline_section)
    section(
        "largest_batch",
        lambda: {
            n: largest_batch(size(n), 2 if dry else 8, 4 if dry else 4096, deadline)
            for n in (("moe-100m",) if dry else ("moe-100m", "moe-800m"))
        },
    )
    report["total_s"] = round(time.perf_counter() - t0, 1)
    write()
    print(f"-> {out / 'device_check.json'} ({report['total_s']} s)")


if __name__ == "__main__":
    main()
