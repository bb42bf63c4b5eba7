"""The optimizer: optax AdamW on a warm-up + cosine-with-hard-restarts schedule (or warmup-stable-decay),
global-norm clipping.

The original trains with Hugging Face's `cosine_with_restarts` (`optimizer.schedule =
"cosine_restarts"`, the default): a linear warm-up from 0 to the peak, then cosine cycles from the
peak to `end_lr_ratio` x peak, each restarting at the peak. Here the warm-up is
`optax.linear_schedule` and the cycles are `optax.sgdr_schedule`, joined at the end of the warm-up.

`optimizer.schedule = "wsd"` is warmup-stable-decay (Hägele et al. 2024, for scaling sweeps): the same
warm-up, the peak held, then a cooldown over the last `cooldown_fraction` of the steps to
`end_lr_ratio` x peak, linear or "1-sqrt" (lr x (1 - (1 - end) sqrt(s)), s the cooldown's progress).
Up to the cooldown the lr does not depend on the run's length, so runs of several lengths share
their stable phase. Gradient accumulation is done inside the train step (train.py), not here: one optimizer step
is one call of the step, whatever the number of micro-batches.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import ml_collections
import optax

from str2_jax.model import layers

SCHEDULES = ("cosine_restarts", "wsd")
COOLDOWN_SHAPES = ("linear", "1-sqrt")


def schedule(opt: ml_collections.ConfigDict, total_steps: int) -> optax.Schedule:
    """lr(step) for `total_steps` optimizer steps."""
    if opt.get("schedule", "cosine_restarts") == "wsd":
        return wsd(opt, total_steps)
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


def wsd(opt: ml_collections.ConfigDict, total_steps: int) -> optax.Schedule:
    """Warmup-stable-decay: lr(step) rises linearly over `warmup_steps`, stays at `lr`, and from
    step t0 = total - round(cooldown_fraction x total) falls to end_lr_ratio x lr at `total_steps`."""
    warmup = min(int(opt.warmup_steps), total_steps)
    t0 = max(total_steps - round(float(opt.cooldown_fraction) * total_steps), warmup)
    length = max(total_steps - t0, 1)
    end, sqrt = float(opt.end_lr_ratio), opt.cooldown_shape == "1-sqrt"

    def cooldown(count):  # count: steps since t0
        s = jnp.clip(count / length, 0.0, 1.0)
        return opt.lr * (1.0 - (1.0 - end) * (jnp.sqrt(s) if sqrt else s))

    stable = optax.constant_schedule(opt.lr)
    parts, bounds = [stable, cooldown], [t0]
    if warmup:
        parts, bounds = [optax.linear_schedule(0.0, opt.lr, warmup), *parts], [warmup, t0]
    return optax.join_schedules(parts, bounds)


def matrices(params) -> dict:
    """True for each parameter that is a matrix in its block (stacked blocks' [L, d] norm scales
    are vectors): the leaves weight decay applies to."""
    return jax.tree_util.tree_map_with_path(
        lambda path, p: p.ndim - layers.is_stacked(path) >= 2, params
    )


def make(
    opt: ml_collections.ConfigDict, total_steps: int, lr: optax.Schedule | None = None
) -> optax.GradientTransformation:
    """clip (global norm) -> AdamW(schedule). Weight decay applies to matrices only, not to biases,
    norm scales or the 1-D learned vectors: what the Hugging Face Trainer of the original does.
    `lr`: another schedule than the config's (scaling/gpu_sweep.py's, traced per member)."""
    parts = []
    if opt.grad_clip > 0:
        parts.append(optax.clip_by_global_norm(opt.grad_clip))
    parts.append(
        optax.adamw(
            schedule(opt, total_steps) if lr is None else lr,
            b1=opt.b1,
            b2=opt.b2,
            eps=opt.eps,
            weight_decay=opt.weight_decay,
            mask=matrices,
        )
    )
    return optax.chain(*parts)
