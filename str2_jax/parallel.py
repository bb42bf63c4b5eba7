"""The device mesh and the one table that maps logical axis names to mesh axes (MaxText style).

Mesh axes: `data` (batch), `fsdp` (batch, and the weights' embed dimension: ZeRO-3-style sharding that
XLA all-gathers under jit), `expert` (MoE experts, and the batch: each expert-axis device brings its
own tokens to the all_to_all), `tensor` (MLP width and attention heads).
Parameters get their shardings from the logical axes they were made with (`str2.logical_axes`)
through `RULES`; activations stay split over BATCH_AXES between blocks. A dimension that
the mesh axis does not divide stays replicated (tiny models on big meshes), so every config runs on
every mesh.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable

import jax
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

MESH_AXES = ("data", "fsdp", "expert", "tensor")
BATCH_AXES = ("data", "fsdp", "expert")  # expert parallelism shards tokens over the expert axis too

#: logical axis -> mesh axes (tried in order; each mesh axis is used once per array)
RULES: dict[str, tuple[str, ...]] = {
    "layers": (),  # the stacked blocks' leading axis (scan_layers): each device holds every layer
    "expert": ("expert",),
    "embed": ("fsdp",),
    "mlp": ("tensor",),
    "heads": ("tensor",),
    "kv_heads": ("tensor",),
    "head_dim": (),
    "vit_embed": ("fsdp",),
    "vit_mlp": ("tensor",),
    "vit_heads": ("tensor",),
    "vit_kv_heads": ("tensor",),
    "vit_head_dim": (),
    "vit_patches": (),
    "patch": (),
    "ego_state": (),
    "point": (),
    "trajectory": (),
    "out": (),
}


@dataclasses.dataclass(frozen=True)
class MeshConfig:
    """Mesh axis sizes; `data=-1` takes whatever devices the other axes leave."""

    data: int = -1
    fsdp: int = 1
    expert: int = 1
    tensor: int = 1

    def shape(self, devices: int) -> dict[str, int]:
        sizes = dataclasses.asdict(self)
        fixed = math.prod(v for k, v in sizes.items() if k != "data")
        if sizes["data"] == -1:
            if devices % fixed:
                raise ValueError(
                    f"mesh {self._describe(sizes)} cannot be filled: {devices} devices are not a multiple of {fixed}"
                )
            sizes["data"] = devices // fixed
        if any(v < 1 for v in sizes.values()):
            raise ValueError(f"mesh axis sizes must be positive: {sizes}")
        need = math.prod(sizes.values())
        if need != devices:
            raise ValueError(f"mesh {self._describe(sizes)} needs {need} devices, found {devices}")
        return sizes

    @staticmethod
    def _describe(sizes: dict[str, int]) -> str:
        return " x ".join(f"{k}={v}" for k, v in sizes.items() if v != 1) or "1"


def make_mesh(config: MeshConfig = MeshConfig(), devices: list | None = None) -> Mesh:
    """A mesh over `devices` (default: all) with axes MESH_AXES, sized by `config`."""
    devices = list(jax.devices() if devices is None else devices)
    sizes = config.shape(len(devices))
    types = (jax.sharding.AxisType.Auto,) * len(MESH_AXES)
    return jax.make_mesh(
        tuple(sizes[a] for a in MESH_AXES), MESH_AXES, axis_types=types, devices=devices
    )


def spec_for(
    logical: tuple[str, ...], shape: tuple[int, ...], mesh: Mesh, rules: dict = RULES
) -> P:
    """The PartitionSpec of an array with these logical axes: each dimension takes the first of its
    rule's mesh axes that is unused, larger than 1 and divides it; otherwise it is replicated."""
    used: set[str] = set()
    out = []
    for name, size in zip(logical, shape, strict=True):
        if name not in rules:
            raise KeyError(f"no sharding rule for logical axis {name!r}; add it to parallel.RULES")
        chosen = None
        for axis in rules[name]:
            n = mesh.shape[axis]
            if axis not in used and n > 1 and size % n == 0:
                chosen = axis
                used.add(axis)
                break
        out.append(chosen)
    return P(*out)


def param_shardings(axes_tree, shapes_tree, mesh: Mesh, rules: dict = RULES):
    """NamedShardings for a params tree, from its logical axes tree (same structure)."""
    is_axes = lambda x: isinstance(x, tuple) and all(isinstance(a, str) for a in x)  # noqa: E731
    return jax.tree.map(
        lambda a, s: NamedSharding(mesh, spec_for(a, s.shape, mesh, rules)),
        axes_tree,
        shapes_tree,
        is_leaf=is_axes,
    )


def on_mesh(fn: Callable, mesh: Mesh) -> Callable:
    """`fn` (typically jitted) always called under `jax.set_mesh(mesh)`: the model reads the mesh
    from the context (`jax.sharding.get_abstract_mesh()`), and jit caches per context mesh, so a
    call outside it would trace an unsharded function."""

    @functools.wraps(fn)
    def run(*args, **kwargs):
        with jax.set_mesh(mesh):
            return fn(*args, **kwargs)

    return run


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Batch arrays: the leading dimension split over the data, fsdp and expert axes."""
    return NamedSharding(mesh, P(BATCH_AXES))


# ---------------------------------------------------------------------- multi-host start-up
def initialize(
    coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None
) -> tuple[int, int]:
    """Joins the processes of a multi-host run (`jax.distributed.initialize`), once, at start-up.

    Explicit arguments win, then the environment (STR2_COORDINATOR "host:port", STR2_NUM_PROCESSES,
    STR2_PROCESS_ID); with none of them, a cluster JAX detects by itself (Slurm with more than one
    task, Cloud TPU pods, Kubernetes / GKE) starts it, and a single process does nothing. On CPU the
    collectives go through gloo. Never called at import time (grain workers import this package).
    Returns (process_index, process_count).
    """
    import os

    coordinator = coordinator or os.environ.get("STR2_COORDINATOR")
    if num_processes is None and "STR2_NUM_PROCESSES" in os.environ:
        num_processes = int(os.environ["STR2_NUM_PROCESSES"])
    if process_id is None and "STR2_PROCESS_ID" in os.environ:
        process_id = int(os.environ["STR2_PROCESS_ID"])
    explicit = coordinator is not None or num_processes is not None or process_id is not None
    cluster = (
        int(os.environ.get("SLURM_NTASKS", "1")) > 1
        or "TPU_WORKER_HOSTNAMES" in os.environ
        or "JOBSET_NAME" in os.environ
    )
    if not explicit and not cluster:
        return 0, 1
    if explicit:
        missing = [
            n
            for n, v in (
                ("coordinator", coordinator),
                ("num_processes", num_processes),
                ("process_id", process_id),
            )
            if v is None
        ]
        if missing and (num_processes or 1) > 1:
            raise ValueError(
                f"a multi-process run needs {', '.join(missing)}: pass them or set STR2_COORDINATOR (host:port), "
                "STR2_NUM_PROCESSES and STR2_PROCESS_ID"
            )
        if (num_processes or 1) == 1:
            return 0, 1
    if (
        jax.config.jax_platforms in (None, "", "cpu")
        or os.environ.get("JAX_PLATFORMS", "") == "cpu"
    ):
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    if explicit:
        jax.distributed.initialize(
            coordinator_address=coordinator, num_processes=num_processes, process_id=process_id
        )
    else:
        jax.distributed.initialize()
    return jax.process_index(), jax.process_count()


def global_batch(local: dict, sharding: NamedSharding, global_batch_size: int) -> dict:
    """This process's rows of a batch -> global arrays split by `sharding` (batch first)."""
    return {
        k: jax.make_array_from_process_local_data(sharding, v, (global_batch_size, *v.shape[1:]))
        for k, v in local.items()
    }


def local_rows(sharding: NamedSharding, global_batch_size: int) -> slice:
    """The contiguous rows of the global batch that this process's devices hold."""
    idx = sharding.addressable_devices_indices_map((global_batch_size,))
    starts = [i[0].start or 0 for i in idx.values()]
    stops = [global_batch_size if i[0].stop is None else i[0].stop for i in idx.values()]
    return slice(min(starts), max(stops))
