"""The optimizer: optax AdamW on a warm-up + cosine-with-hard-restarts schedule, global-norm clipping.

The original trains with Hugging Face's `cosine_with_restarts`: a linear warm-up from 0 to the peak,
then cosine cycles from the peak to `end_lr_ratio` x peak, each restarting at the peak. Here the
warm-up is `optax.linear_schedule` and the cycles are `optax.sgdr_schedule`, joined at the end of the
warm-up. Gradient accumulation is done inside the train step (train.py), not here: one optimizer step
is one call of the step, whatever the number of micro-batches.
"""

from __future__ import annotations

import math

import jax
import ml_collections
import optax


def schedule(opt: ml_collections.ConfigDict, total_steps: int) -> optax.Schedule:
    """lr(step) for `total_steps` optimizer steps."""
    warmup = min(int(opt.warmup_steps), total_steps)
    rest = max(total_steps - warmup, 1)
    period = int(opt.restart_period) or rest
    cycle = {
        "init_value": opt.lr,
        "peak_value": opt.lr,
        "warmup_steps": 0,
        "decay_steps": period,
        "end_value": opt.lr * opt.end_lr_ratio,
    }
    cycles = optax.sgdr_schedule([cycle] * math.ceil(rest / period))
    if warmup == 0:
        return cycles
    return optax.join_schedules([optax.linear_schedule(0.0, opt.lr, warmup), cycles], [warmup])


def make(opt: ml_collections.ConfigDict, total_steps: int) -> optax.GradientTransformation:
    """clip (global norm) -> AdamW(schedule). Weight decay applies to matrices only, not to biases,
    norm scales or the 1-D learned vectors: what the Hugging Face Trainer of the original does."""
    parts = []
    if opt.grad_clip > 0:
        parts.append(optax.clip_by_global_norm(opt.grad_clip))
    parts.append(
        optax.adamw(
            schedule(opt, total_steps),
            b1=opt.b1,
            b2=opt.b2,
            eps=opt.eps,
            weight_decay=opt.weight_decay,
            mask=lambda params: jax.tree.map(lambda p: p.ndim >= 2, params),
        )
    )
    return optax.chain(*parts)
