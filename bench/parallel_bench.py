"""Sharded train-step shapes on 8 fake CPU devices: step time and what each collective moves.

    python bench/parallel_bench.py [--steps 3]

For each mesh, the loss forward + backward of a small expert-parallel STR2 (experts over `expert`
when it has more than one device), jitted with the parameter and batch shardings of parallel.py.
Collective bytes are read off the compiled per-device HLO: the result size of every all-to-all,
all-reduce, all-gather, reduce-scatter and collective-permute, per step and per device. Beside the
all-to-all figure, the analytic minimum of the dispatch: per MoE layer, forward and backward, out and
back, (n_ep - 1) / n_ep of the E x C x d capacity buffer. Fake CPU devices share the host's cores,
so step times show overheads, not scaling.
"""

from __future__ import annotations

import os

os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=8"
)

import argparse
import re
import sys
import time
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax
import numpy as np
from machine import describe

from str2_jax import parallel
from str2_jax.model import moe, str2

MESHES = [dict(data=8), dict(data=2, expert=4), dict(data=1, expert=8), dict(fsdp=2, expert=4)]
COLLECTIVES = ("all-to-all", "all-reduce", "all-gather", "reduce-scatter", "collective-permute")
_BYTES = {
    "f32": 4,
    "bf16": 2,
    "f16": 2,
    "s32": 4,
    "u32": 4,
    "s8": 1,
    "u8": 1,
    "pred": 1,
    "f64": 8,
    "s64": 8,
}


def collective_bytes(hlo: str) -> dict[str, int]:
    """Result bytes of each collective kind in an HLO module (per device)."""
    out: dict[str, int] = defaultdict(int)
    for line in hlo.splitlines():
        m = re.search(r"=\s*(.*?)\s(" + "|".join(COLLECTIVES) + r")(-start)?\(", line)
        if not m:
            continue
        for dtype, dims in re.findall(r"(\w+)\[([\d,]*)\]", m.group(1)):
            n = int(np.prod([int(x) for x in dims.split(",") if x])) if dims else 1
            out[m.group(2)] += n * _BYTES.get(dtype, 4)
    return dict(out)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=3)
    a = p.parse_args()
    print(describe(f"jax {jax.__version__}, {jax.device_count()} fake CPU devices"))
    config = str2.ModelConfig(
        image=64,
        d_model=64,
        layers=2,
        heads=4,
        kv_heads=2,
        mlp=256,
        vit_width=32,
        capacity_factor=1.25,
        moe_groups=8,
    )
    B = 8
    batch = str2.example_batch(config, B)
    params = str2.init(config, jax.random.key(0))
    tokens_per_group = config.seq_len * B // config.moe_groups
    C = moe.capacity_of(tokens_per_group, config.backbone.moe)
    print(
        f"model: d {config.d_model}, {config.layers} layers, {config.experts} experts top-{config.top_k}, {config.seq_len} tokens x batch {B}; capacity {C} per expert per group\n"
    )
    print(
        f"{'mesh':<22} {'step ms':>9}  "
        + "  ".join(f"{c:>18}" for c in COLLECTIVES)
        + f"  {'all-to-all min':>15}"
    )
    for shape in MESHES:
        mesh = parallel.make_mesh(parallel.MeshConfig(**shape))
        ep = mesh.shape["expert"] > 1
        p_sh = parallel.param_shardings(str2.logical_axes(config), params, mesh)
        b_sh = {k: parallel.batch_sharding(mesh) for k in batch}

        def step(prm, b, mesh=mesh if ep else None):
            return jax.value_and_grad(lambda q: str2.loss(config, q, b, mesh=mesh)[0])(prm)

        fn = jax.jit(step, in_shardings=(p_sh, b_sh))
        args = (jax.device_put(params, p_sh), jax.device_put(batch, b_sh))
        hlo = fn.lower(*args).compile().as_text()
        jax.block_until_ready(fn(*args))
        best = float("inf")
        for _ in range(a.steps):
            t = time.perf_counter()
            jax.block_until_ready(fn(*args))
            best = min(best, time.perf_counter() - t)
        moved = collective_bytes(hlo)
        n_ep = mesh.shape["expert"]
        minimum = (
            config.layers * 2 * 2 * config.experts * C * config.d_model * 4 * (n_ep - 1) / n_ep
            if ep
            else 0
        )
        name = " x ".join(f"{k}={v}" for k, v in shape.items())
        cells = "  ".join(f"{moved.get(c, 0) / 1e6:15.2f} MB" for c in COLLECTIVES)
        print(f"{name:<22} {best * 1e3:9.1f}  {cells}  {minimum / 1e6:12.2f} MB")


if __name__ == "__main__":
    main()
