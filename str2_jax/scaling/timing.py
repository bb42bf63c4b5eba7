"""The measured cost of a sweep point before it runs: each size's train step timed on this
machine (the sweep's `--plan`, configs/sweeps/gpu15.py's budgets).

The step is str2_jax.train's own (fwd + bwd + clip + AdamW, jitted, donated state) on a random
batch of the sweep's batch size; the first call (compile and run) is timed apart.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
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


def pinned_step_rate(
    train_config: str, size: str, overrides: dict, batch_size: int, cores: list[int]
) -> dict[str, float]:
    """step_rate of a sweep point's model measured the way the sweep's local backend runs it: in
    a process pinned to `cores` (one slot's share). A step on 1 of 2 cores is not half the
    2-core one (XLA:CPU does not scale linearly), so the plan times what will run."""
    command = [sys.executable, "-m", "str2_jax.scaling.timing", train_config, size]
    command += [json.dumps(overrides), str(batch_size)]
    done = subprocess.run(
        command,
        capture_output=True,
        text=True,
        preexec_fn=lambda: os.sched_setaffinity(0, cores),
    )
    if done.returncode != 0:
        raise SystemExit(f"error: timing {size} on cores {cores} failed:\n{done.stderr[-1500:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


if __name__ == "__main__":  # pinned_step_rate's child: <train config> <size> <overrides> <batch>
    from str2_jax.scaling.sweep import train_config as load

    path, name, extra, batch = sys.argv[1:5]
    rate = step_rate(cfg.model_config(load(path, name, json.loads(extra))), int(batch))
    print(json.dumps({**rate, "cores": len(os.sched_getaffinity(0))}))
