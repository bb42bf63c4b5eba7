"""Trains a tiny expert-parallel STR2 for 3 AdamW steps on a (data=2, expert=4) mesh of 8 devices,
as one process with 8 CPU devices or as one of two processes with 4 each; process 0 saves the final
parameters. Used by tests/test_multihost.py.

    python tests/helpers/multihost_train.py --devices 8 --out ref.npz
    python tests/helpers/multihost_train.py --devices 4 --coordinator 127.0.0.1:PORT --num-processes 2 --process-id I --out mp.npz
"""

import argparse
import os
import sys

p = argparse.ArgumentParser()
p.add_argument("--devices", type=int, required=True)
p.add_argument("--coordinator")
p.add_argument("--num-processes", type=int)
p.add_argument("--process-id", type=int)
p.add_argument("--out", required=True)
a = p.parse_args()
os.environ["XLA_FLAGS"] = " ".join(  # keep the suite's other XLA flags
    [f for f in os.environ.get("XLA_FLAGS", "").split() if "device_count" not in f]
    + [f"--xla_force_host_platform_device_count={a.devices}"]
)
os.environ["JAX_PLATFORMS"] = "cpu"

import functools  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
from jax.experimental import multihost_utils  # noqa: E402

from str2_jax import parallel  # noqa: E402
from str2_jax.model import str2  # noqa: E402

index, count = parallel.initialize(a.coordinator, a.num_processes, a.process_id)
config = str2.ModelConfig(image=32)  # dropless: the ring over the expert axis
mesh = parallel.make_mesh(parallel.MeshConfig(data=2, expert=4))
params = str2.init(config, jax.random.key(0))  # identical on every process
p_sh = parallel.param_shardings(str2.logical_axes(config), params, mesh)
params = jax.tree.map(
    lambda x, s: jax.make_array_from_callback(x.shape, s, lambda i, x=x: np.asarray(x)[i]),
    params,
    p_sh,
)
b_sh = parallel.batch_sharding(mesh)
tx = optax.adamw(1e-3, weight_decay=0.01)
opt_state = jax.jit(tx.init)(params)


@functools.partial(parallel.on_mesh, mesh=mesh)
@jax.jit
def step(params, opt_state, batch):
    (loss, _), grads = jax.value_and_grad(lambda p: str2.loss(config, p, batch), has_aux=True)(
        params
    )
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss


rows = parallel.local_rows(b_sh, 8)
for k in range(3):
    # the same global batch everywhere; each feeds its rows
    full = str2.example_batch(config, 8, seed=k)
    local = {name: np.asarray(v)[rows] for name, v in full.items()}
    params, opt_state, loss = step(params, opt_state, parallel.global_batch(local, b_sh, 8))
final = multihost_utils.process_allgather(params, tiled=True)
if index == 0:
    flat = {
        jax.tree_util.keystr(k): np.asarray(v)
        for k, v in jax.tree_util.tree_leaves_with_path(final)
    }
    np.savez(a.out, **flat)
print(
    f"process {index}/{count}: loss {float(np.asarray(loss.addressable_data(0))):.6f}",
    file=sys.stderr,
)
