"""The measured cost of a sweep point before it runs: each size's train step timed on this
machine (the sweep's `--plan`, configs/sweeps/gpu15.py's budgets).

The step is str2_jax.train's own (fwd + bwd + clip + AdamW, jitted, donated state) on a random
batch of the sweep's batch size; the first call (compile and run) is timed apart.
"""

from __future__ import annotations

import time

import jax

from str2_jax import config as cfg
from str2_jax import optim, parallel, train
from str2_jax.model import counting, str2


def train_step_setup(model: str2.ModelConfig, batch_size: int) -> tuple[dict, object, dict]:
    """(state, jitted train step, random batch) of str2_jax.train's step on the first device."""
    opt = cfg.base().optimizer
    tx = optim.make(opt, 1000)
    mesh = parallel.make_mesh(parallel.MeshConfig(), devices=jax.devices()[:1])
    state = train.init_state(model, tx, 0, mesh)
    step = train.make_train_step(model, tx, optim.schedule(opt, 1000), mesh)
    return state, step, str2.example_batch(model, batch_size)


def step_rate(model: str2.ModelConfig, batch_size: int, steps: int = 3) -> dict[str, float]:
    """{"compile_s": the first call, "step_s": the best of `steps` more, "samples_per_s",
    "flops_per_s": counted model FLOPs per second} of one train step on the first device."""
    state, step, batch = train_step_setup(model, batch_size)
    t = time.perf_counter()
    state, scalars = step(state, batch, None)
    jax.block_until_ready(scalars["total"])
    compile_s = time.perf_counter() - t
    best = float("inf")
    for _ in range(steps):
        t = time.perf_counter()
        state, scalars = step(state, batch, None)
        jax.block_until_ready(scalars["total"])
        best = min(best, time.perf_counter() - t)
    flops = counting.flops_per_sample(model)["forward_backward"]
    return {
        "compile_s": compile_s,
        "step_s": best,
        "samples_per_s": batch_size / best,
        "flops_per_s": batch_size * flops / best,
    }
