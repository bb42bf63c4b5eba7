"""The grain input pipeline: cache windows -> batches of bit-packed samples on the mesh.

    MapDataset.source(WindowSource) [-> fixed subset] -> seed -> shuffle -> repeat -> this process's slice
      -> random_map(window -> sample: augment, rasterize, pack) -> batch(drop_remainder)
      -> to_iter_dataset -> mp_prefetch(workers)            (then `device_put_batch` per step)

Batching happens on the MapDataset, so batch i is the same elements whatever the worker count: with
W workers, worker k makes batches k, k + W, ... and grain interleaves them back in order. The
per-process slice comes after the global shuffle, so the processes' shards of each epoch are
disjoint and together cover it. Randomness (shuffle order, augmentation) comes from the one seed
and the element index only, so the iterator state (grain's checkpointable `get_state`) resumes
exactly. Inside workers OpenCV runs single-threaded (`cv2.setNumThreads(0)`): the workers are the
parallelism.
"""

from __future__ import annotations

import dataclasses
import threading
from typing import Any

import grain
import numpy as np

from str2_jax.data.cache_source import WindowSource
from str2_jax.data.raster import Rasterizer
from str2_jax.data.sample import SampleConfig, make_sample

LIMIT_SEED = 20_240_101


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    cache_dir: str
    split: str = "train"
    batch_size: int = 8
    seed: int = 0
    shuffle: bool = True
    num_epochs: int | None = None  # None: repeat forever
    workers: int = 0  # grain worker processes (0: read in this process)
    worker_buffer: int = 2  # batches prefetched per worker process
    # threads per process reading elements; None: 2, or 1 per worker
    read_threads: int | None = None
    # batches prefetched by those threads (grain's default, 500, is 2.9 GB here)
    read_buffer: int = 2
    on_error: str = "raise"  # or "skip" (see WindowSource)
    drop_remainder: bool = True  # False: the last batch of a finite pass may be short
    limit: int = 0  # keep only the first `limit` windows of one fixed permutation (0: all)
    scenarios: int = 0  # keep only the windows of `scenarios` records, nested (0: all)
    sample: SampleConfig = SampleConfig()


class WindowToSample(grain.transforms.RandomMap):
    """A WindowSource item -> a sample dict (see str2_jax.data.sample).

    grain reads elements from a thread pool, so each thread gets its own Rasterizer (scratch image).
    """

    def __init__(self, config: SampleConfig):
        self.config = config
        self._local = threading.local()

    def random_map(
        self, element: dict[str, Any], rng: np.random.Generator
    ) -> dict[str, np.ndarray]:
        rasterizer = getattr(self._local, "rasterizer", None)
        if rasterizer is None:
            rasterizer = self._local.rasterizer = Rasterizer(self.config.raster)
        sample = make_sample(
            element["scenario"],
            element["t0"],
            element["record"],
            self.config,
            rng=rng,
            prepared=element["plan"],
            rasterizer=rasterizer,
        )
        sample["skipped"] = np.int32(element.get("skipped", 0))  # bad-record windows passed over
        return sample

    def __getstate__(self) -> dict[str, Any]:
        return {"config": self.config}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.config = state["config"]
        self._local = threading.local()


def _worker_init(worker_index: int, worker_count: int) -> None:
    import cv2

    cv2.setNumThreads(0)


def fixed_subset(ds: grain.MapDataset, k: int) -> grain.MapDataset:
    """The first k items of `ds` in one permutation that does not depend on the run's seed
    (LIMIT_SEED): the windows `data.train_windows = k` keeps; smaller subsets nest in larger ones."""
    return ds.shuffle(seed=LIMIT_SEED)[:k]


def make_dataset(
    config: PipelineConfig, process_index: int | None = None, process_count: int | None = None
) -> grain.IterDataset:
    """The pipeline for this process (defaults: `jax.process_index()` / `jax.process_count()`)."""
    if process_index is None or process_count is None:
        import jax

        process_index, process_count = jax.process_index(), jax.process_count()
    source = WindowSource(
        config.cache_dir, config.split, on_error=config.on_error, scenarios=config.scenarios
    )
    ds = grain.MapDataset.source(source)
    if config.limit:
        if config.limit > len(source):
            raise ValueError(
                f"limit {config.limit} > the {len(source)} windows of the {config.split!r} split"
            )
        ds = fixed_subset(ds, config.limit)
    ds = ds.seed(config.seed)
    if config.shuffle:
        ds = ds.shuffle()
    ds = ds.repeat(config.num_epochs)
    ds = ds[process_index::process_count]
    ds = ds.random_map(WindowToSample(config.sample))
    ds = ds.batch(config.batch_size, drop_remainder=config.drop_remainder)
    threads = config.read_threads or (1 if config.workers > 0 else 2)
    it = ds.to_iter_dataset(
        grain.ReadOptions(num_threads=threads, prefetch_buffer_size=config.read_buffer)
    )
    if config.workers > 0:
        it = it.mp_prefetch(
            grain.MultiprocessingOptions(
                num_workers=config.workers, per_worker_buffer_size=config.worker_buffer
            ),
            worker_init_fn=_worker_init,
        )
    return it


MODEL_KEYS = ("raster_high", "raster_low", "ego_past", "target", "target_valid")


def model_inputs(batch: dict[str, np.ndarray], sharding) -> dict[str, Any]:
    """The model's arrays of a host batch (MODEL_KEYS), as global arrays on the mesh."""
    return device_put_batch({k: batch[k] for k in MODEL_KEYS}, sharding)


def device_put_batch(batch: dict[str, np.ndarray], sharding) -> dict[str, Any]:
    """This process's part of the global batch -> global jax Arrays split along the batch axis by
    `sharding` (a `NamedSharding` whose spec names the batch mesh axes first)."""
    import jax

    return {
        k: jax.make_array_from_process_local_data(sharding, np.asarray(v)) for k, v in batch.items()
    }


def host_to_device_bytes(batch: dict[str, np.ndarray]) -> int:
    """Bytes one host sends to its devices for this batch."""
    return int(sum(np.asarray(v).nbytes for v in batch.values()))
