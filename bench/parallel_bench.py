"""Sharded train-step shapes on 8 fake CPU devices: step time and what each collective moves.

    python bench/parallel_bench.py [--steps 3]

For each mesh and MoE strategy (the dropless default and the opt-in capacity), the loss forward +
backward of a small STR2 (experts over `expert` when it has more than one device), jitted with the
parameter and batch shardings of parallel.py. Collective bytes are read off the compiled per-device
HLO: the result size of every all-to-all, all-reduce, all-gather, reduce-scatter and
collective-permute, per step and per device. Beside them, the MoE layer's own analytic result bytes
(moe_ep.py), per step and device, with N_l = B T / (data fsdp expert) tokens per device:
- dropless ring, per layer: all-gather (2 d + 2 k) n_ep N_l values (forward: the tokens, their expert
  ids and weights; backward: the output gradient), reduce-scatter (2 d + k) N_l (forward: the
  outputs; backward: the token and weight gradients);
- capacity all_to_all, per layer: 4 buffers of E B_l C d (dispatch and return, forward and backward).
What the HLO shows beyond these is GSPMD's own (FSDP weight gathers, gradient all-reduces). Fake
CPU devices share the host's cores, so step times show overheads, not scaling.
"""

from __future__ import annotations

import os

os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=8"
)

import argparse
import dataclasses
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


def moe_analytic(config, B: int, mesh_shape: dict[str, int], strategy: str) -> dict[str, float]:
    """The MoE layers' collective result bytes per step and device (see the module docstring)."""
    n_ep = mesh_shape.get("expert", 1)
    if n_ep == 1:
        return {}
    shards = mesh_shape.get("data", 1) * mesh_shape.get("fsdp", 1) * n_ep
    B_l = B // shards
    N_l, d, k, E, L = (
        B_l * config.seq_len,
        config.d_model,
        config.top_k,
        config.experts,
        config.layers,
    )
    if strategy == "capacity":
        C = moe.capacity_of(config.seq_len, config)
        return {"all-to-all": L * 4 * E * B_l * C * d * 4}
    return {
        "all-gather": L * (2 * d + 2 * k) * n_ep * N_l * 4,
        "reduce-scatter": L * (2 * d + k) * N_l * 4,
    }


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=3)
    a = p.parse_args()
    print(describe(f"jax {jax.__version__}, {jax.device_count()} fake CPU devices"))
    base = str2.ModelConfig(
        image=64, d_model=64, layers=2, heads=4, kv_heads=2, mlp=256, vit_width=32
    )
    B = 8
    batch = str2.example_batch(base, B)
    params = str2.init(base, jax.random.key(0))
    print(
        f"model: d {base.d_model}, {base.layers} layers, {base.experts} experts top-{base.top_k}, "
        f"{base.seq_len} tokens x batch {B}; capacity (cf 1.25) "
        f"{moe.capacity_of(base.seq_len, base)} slots per expert per sample\n"
    )
    print("collective result MB per step and device: measured in the HLO / the MoE's analytic")
    print(
        f"{'mesh':<20} {'strategy':<9} {'step ms':>8}  "
        + "  ".join(f"{c:>20}" for c in COLLECTIVES)
    )
    for shape in MESHES:
        mesh = parallel.make_mesh(parallel.MeshConfig(**shape))
        ep = mesh.shape["expert"] > 1  # the model goes expert-parallel under the mesh
        p_sh = parallel.param_shardings(str2.logical_axes(base), params, mesh)
        b_sh = {k: parallel.batch_sharding(mesh) for k in batch}
        for strategy in ("dropless", "capacity") if ep else ("dropless",):
            config = dataclasses.replace(base, moe_strategy=strategy)

            def step(prm, b, config=config):
                return jax.value_and_grad(lambda q: str2.loss(config, q, b)[0])(prm)

            fn = parallel.on_mesh(jax.jit(step, in_shardings=(p_sh, b_sh)), mesh)
            args = (jax.device_put(params, p_sh), jax.device_put(batch, b_sh))
            with jax.set_mesh(mesh):
                hlo = jax.jit(step, in_shardings=(p_sh, b_sh)).lower(*args).compile().as_text()
            jax.block_until_ready(fn(*args))
            best = float("inf")
            for _ in range(a.steps):
                t = time.perf_counter()
                jax.block_until_ready(fn(*args))
                best = min(best, time.perf_counter() - t)
            moved = collective_bytes(hlo)
            analytic = moe_analytic(config, B, shape, strategy)
            name = " x ".join(f"{k}={v}" for k, v in shape.items())
            cells = "  ".join(
                f"{moved.get(c, 0) / 1e6:9.2f} / "
                + (f"{analytic[c] / 1e6:7.2f}" if c in analytic else f"{'-':>7}")
                for c in COLLECTIVES
            )
            print(f"{name:<20} {strategy:<9} {best * 1e3:8.1f}  {cells}")


if __name__ == "__main__":
    main()
