"""The training configuration: one ml_collections ConfigDict, its schema, and its validation.

A config file (configs/*.py) defines `get_config()` that starts from `base()` and changes values;
`python -m str2_jax.train --config configs/X.py --config.optimizer.lr=1e-3` overrides any of them.
`validate` runs before anything else: a key that is not in the schema, a value of the wrong type, or
an impossible combination is an error that names the key (and the closest known key).

Sections (see `base` for every key and its default):
- `model`: the ModelConfig fields (str2_jax/model/str2.py), from a named size (`model_name`).
- `data`: where samples come from. `source="synthetic"` builds (once, then reuses) a cache of
  `synthetic_scenarios` procedural scenarios at `cache_dir`; `source="cache"` reads an existing cache
  folder at `cache_dir` (built by `python -m str2_jax.data.cache` from Argoverse 2, ScenarioNet, ...).
- `optimizer`: AdamW, warm-up then cosine with hard restarts, clipping, accumulation (optim.py).
- `mesh`, `checkpoint`, `eval`, `log`, `profile`: as named.
"""

from __future__ import annotations

import dataclasses
import difflib
import fcntl
import json
import math
import sys
from pathlib import Path
from typing import Any

import ml_collections

from str2_jax import optim
from str2_jax.data.pipeline import PipelineConfig
from str2_jax.data.sample import SampleConfig
from str2_jax.model import sizes
from str2_jax.model.str2 import ModelConfig
from str2_jax.parallel import MeshConfig


class ConfigError(ValueError):
    """A config that cannot run: names the key."""


def model_section(size: str, **overrides) -> ml_collections.ConfigDict:
    """The `model` section of a named size (str2_jax/model/sizes.py), with field overrides."""
    return ml_collections.ConfigDict(dataclasses.asdict(sizes.get(size, **overrides)))


def base(size: str = "ladder-0", **model_overrides) -> ml_collections.ConfigDict:
    """Every key with its default. Units: steps are optimizer steps, batch sizes are samples."""
    c = ml_collections.ConfigDict()
    c.model_name = size
    c.model = model_section(size, **model_overrides)
    # CPKS: the K-means proposals .npy [K, 80, 3] (python -m str2_jax.proposals)
    c.proposals_path = ""
    c.seed = 0  # parameter init and the data order
    c.steps = 200
    c.batch_size = 8  # global, over all processes and devices

    c.data = ml_collections.ConfigDict()
    c.data.source = "synthetic"  # "synthetic" | "cache"
    c.data.cache_dir = ""  # "" with synthetic: cache/synthetic-n{scenarios}-s{seed}
    c.data.synthetic_scenarios = 200
    c.data.synthetic_seed = 0
    c.data.train_windows = 0  # use only the first D windows of the shuffled train split (0: all)
    # use only the windows of the first D scenarios of the train split, nested (0: all)
    c.data.train_scenarios = 0
    c.data.workers = 0  # grain worker processes (0: in the training process)
    c.data.augment = True  # the original's ego-pose perturbation (sample.py)
    c.data.on_error = "raise"  # or "skip" bad records
    c.data.verify = False  # check every shard's sha256 against the manifest before starting

    c.optimizer = ml_collections.ConfigDict()
    c.optimizer.lr = 5e-5  # peak; the original's (HF Trainer default)
    c.optimizer.weight_decay = 0.01
    c.optimizer.b1 = 0.9
    c.optimizer.b2 = 0.999
    c.optimizer.eps = 1e-8
    c.optimizer.warmup_steps = 50
    c.optimizer.schedule = "cosine_restarts"  # the original's; or "wsd" (optim.py)
    c.optimizer.restart_period = 0  # cosine cycle length in steps (0: one cycle to the end)
    c.optimizer.cooldown_fraction = 0.2  # wsd: the last fraction of the steps, decaying
    c.optimizer.cooldown_shape = "linear"  # wsd: "linear" or "1-sqrt"
    c.optimizer.end_lr_ratio = 0.0  # lr at the end of each cycle / peak
    c.optimizer.grad_clip = 1.0  # global-norm clipping (0: off)
    c.optimizer.accumulation = 1  # micro-batches per step (the batch is split, gradients averaged)

    c.mesh = ml_collections.ConfigDict(dataclasses.asdict(MeshConfig()))

    c.checkpoint = ml_collections.ConfigDict()
    c.checkpoint.every = 100  # steps (and always at the end)
    c.checkpoint.keep = 3
    # steps whose checkpoint is also copied to <workdir>/branches/<step> and kept: the stable-phase
    # states that a sweep's cooldown branches start from (scaling/sweep.py)
    c.checkpoint.branch_steps = ()
    c.checkpoint.async_save = True
    # resume from this step (-1: the latest); newer checkpoints are renamed <step>.set-aside
    c.checkpoint.restore_step = -1

    c.eval = ml_collections.ConfigDict()
    c.eval.every = 0  # steps (0: only at the end; -1: never)
    c.eval.batches = 8  # validation batches per evaluation (0: the whole split)
    c.eval.generate_batches = 0  # > 0: generate (ADE, OLS) on the first ones only; the loss on all
    c.eval.batch_size = 8
    c.eval.ols_rate = "1hz"  # "1hz" (nuPlan) | "10hz" (the original code)

    c.log = ml_collections.ConfigDict()
    c.log.every = 10  # steps between scalar records
    c.log.progress = True  # the tqdm bar
    c.log.tensorboard = True
    # FLOP/s per device for the logged mfu (model FLOP/s over devices x this); 0: the chip's known
    # dense bf16 peak (counting.PEAK_FLOPS), no mfu where it is unknown (CPUs)
    c.log.peak_flops = 0.0

    c.profile = ml_collections.ConfigDict()
    c.profile.start = -1  # first profiled step (-1: off)
    c.profile.steps = 3
    return c


def paper(size: str, sequence: str) -> ml_collections.ConfigDict:
    """The paper-sized configs (configs/paper.py) with the original's recipe (its paper and public
    code): AdamW lr 5e-5, weight decay 0.01, 50 warm-up steps, cosine with hard restarts, global
    batch 128, bf16 compute (parameters and optimizer state stay f32). The blocks run as a
    `lax.scan` over stacked parameters (`model.scan_layers`): the 100m step compiles 2.3x faster on
    CPU for the same step time (bench/RESULTS.md); `--config.model.scan_layers=false` unrolls them, and
    checkpoints of either layout restore into the other.

    Data: synthetic by default, so the config runs anywhere; for real logs build a cache and point
    the run at it:

        python -m str2_jax.data.cache --source av2 --input /data/av2/train --output /data/cache/av2
        python -m str2_jax.train --config configs/paper.py:moe-100m --workdir runs/cks100m \\
            --config.data.source=cache --config.data.cache_dir=/data/cache/av2
    """
    c = base(size, sequence=sequence, dtype="bfloat16")
    c.model.scan_layers = True
    c.steps = 100_000
    c.batch_size = 128
    c.optimizer.lr = 5e-5
    c.optimizer.weight_decay = 0.01
    c.optimizer.warmup_steps = 50
    c.optimizer.restart_period = 20_000  # cosine cycles of 20k steps, each restarting at the peak
    c.data.synthetic_scenarios = 20_000
    c.data.workers = 8
    c.checkpoint.every = 1000
    c.eval.every = 5000
    c.eval.batches = 64
    c.eval.batch_size = 64
    c.log.every = 50
    if sequence == "cpks":
        # python -m str2_jax.proposals --cache ... --out
        c.proposals_path = "cache/proposals-k512.npy"
    return c


def parse_arg(arg: str | None, **defaults: str) -> ml_collections.ConfigDict:
    """A config file's argument (`--config file.py:ARG`), big_vision style: "key=value,key=value"
    over `defaults`; a bare first item sets the first key ("moe-800m" -> size=moe-800m). Unknown
    keys are an error naming the known ones."""
    out = ml_collections.ConfigDict(dict(defaults))
    keys = list(defaults)
    for i, item in enumerate(x for x in (arg or "").split(",") if x):
        key, sep, value = item.partition("=")
        if not sep:
            if i != 0:
                raise ConfigError(f"config argument {item!r}: write key=value (keys: {keys})")
            key, value = keys[0], item
        if key not in defaults:
            raise ConfigError(f"config argument {key!r} is not one of {keys}")
        out[key] = value
    return out


def _walk(d: ml_collections.ConfigDict, prefix: str = ""):
    for k, v in d.items():
        if isinstance(v, ml_collections.ConfigDict):
            yield from _walk(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


CUSTOM_MODEL = "custom"  # model_name of a model section that is no named size
SIZE_FIELDS = (
    "d_model", "layers", "heads", "kv_heads", "mlp", "experts", "top_k",
    "vit_width", "vit_depth", "vit_heads", "vit_mlp",
)  # fmt: skip


def _check_model_name(config: ml_collections.ConfigDict) -> None:
    """model_name must be a named size that the model section's size fields agree with (or
    "custom"): renaming a run must not pass for changing its model, nor the reverse."""
    name = config.get("model_name", CUSTOM_MODEL)
    if name == CUSTOM_MODEL:
        return
    try:
        size = sizes.get(name)
    except KeyError as e:
        raise ConfigError(f"config key 'model_name': {e.args[0]}") from None
    differ = [
        f"{f} {config.model.get(f)!r}, not {getattr(size, f)!r}"
        for f in SIZE_FIELDS
        if config.model.get(f) != getattr(size, f)
    ]
    if differ:
        raise ConfigError(
            f"config key 'model_name': {name!r} does not describe the model section "
            f"({'; '.join(differ)}); pick a size with the config file's argument "
            f"(e.g. configs/ladder.py:ladder-3), or set --config.model_name={CUSTOM_MODEL}"
        )


def validate(config: ml_collections.ConfigDict) -> None:
    """Raises ConfigError naming the first unknown key, wrong type or impossible combination."""
    name = config.get("model_name", CUSTOM_MODEL)
    _check_model_name(config)
    schema = dict(_walk(base("ladder-0" if name == CUSTOM_MODEL else name)))
    for key, value in _walk(config):
        if key not in schema:
            close = difflib.get_close_matches(key, schema, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ConfigError(f"unknown config key {key!r}{hint}")
        want = schema[key]
        if want is not None and value is not None and not _same_kind(want, value):
            raise ConfigError(
                f"config key {key!r} is {type(value).__name__} {value!r}, expected {type(want).__name__}"
            )
    try:
        model = model_config(config)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"config section 'model': {e}") from e
    _check(config.data.source in ("synthetic", "cache"), "data.source", "'synthetic' or 'cache'")
    _check(
        config.data.source != "cache" or bool(config.data.cache_dir),
        "data.cache_dir",
        "a cache folder when data.source='cache'",
    )
    _check(config.steps > 0, "steps", "> 0")
    _check(config.batch_size > 0, "batch_size", "> 0")
    acc = config.optimizer.accumulation
    _check(
        acc >= 1 and config.batch_size % acc == 0,
        "optimizer.accumulation",
        f">= 1 and a divisor of batch_size {config.batch_size}",
    )
    _check(config.optimizer.lr > 0, "optimizer.lr", "> 0")
    _check(config.optimizer.warmup_steps >= 0, "optimizer.warmup_steps", ">= 0")
    _check(config.optimizer.restart_period >= 0, "optimizer.restart_period", ">= 0")
    _check(
        config.optimizer.schedule in optim.SCHEDULES,
        "optimizer.schedule",
        " or ".join(map(repr, optim.SCHEDULES)),
    )
    _check(
        0.0 < config.optimizer.cooldown_fraction <= 1.0, "optimizer.cooldown_fraction", "in (0, 1]"
    )
    _check(
        config.optimizer.cooldown_shape in optim.COOLDOWN_SHAPES,
        "optimizer.cooldown_shape",
        " or ".join(map(repr, optim.COOLDOWN_SHAPES)),
    )
    _check(config.checkpoint.every > 0, "checkpoint.every", "> 0")
    _check(config.checkpoint.keep >= 1, "checkpoint.keep", ">= 1")
    _check(
        all(0 < int(s) <= config.steps for s in config.checkpoint.branch_steps),
        "checkpoint.branch_steps",
        "steps in (0, steps]",
    )
    _check(config.eval.generate_batches >= 0, "eval.generate_batches", ">= 0")
    _check(config.log.every > 0, "log.every", "> 0")
    _check(config.eval.ols_rate in ("1hz", "10hz"), "eval.ols_rate", "'1hz' or '10hz'")
    _check(config.data.on_error in ("raise", "skip"), "data.on_error", "'raise' or 'skip'")
    _check(
        model.sequence != "cpks" or bool(config.proposals_path),
        "proposals_path",
        "the K-means proposals file for a CPKS model (python -m str2_jax.proposals)",
    )


def _same_kind(want: Any, value: Any) -> bool:
    if isinstance(want, bool) or isinstance(value, bool):
        return isinstance(want, bool) == isinstance(value, bool)
    if isinstance(want, (int, float)):
        return isinstance(value, (int, float)) and (
            isinstance(want, float) or float(value).is_integer()
        )
    return isinstance(value, type(want))


def _check(ok: bool, key: str, expected: str) -> None:
    if not ok:
        raise ConfigError(f"config key {key!r}: expected {expected}")


def model_config(config: ml_collections.ConfigDict) -> ModelConfig:
    """The ModelConfig of the `model` section (ints kept ints, tuples restored)."""
    fields = {f.name: f for f in dataclasses.fields(ModelConfig)}
    values = {k: v for k, v in config.model.to_dict().items() if k in fields}
    return ModelConfig(**values)


def mesh_config(config: ml_collections.ConfigDict) -> MeshConfig:
    return MeshConfig(**config.mesh.to_dict())


def cache_dir(config: ml_collections.ConfigDict) -> str:
    """Where the samples' cache folder is (the synthetic default is named by its settings)."""
    d = config.data
    if d.cache_dir:
        return d.cache_dir
    return f"cache/synthetic-n{d.synthetic_scenarios}-s{d.synthetic_seed}"


def pipeline_config(
    config: ml_collections.ConfigDict, split: str, batch_size: int, process_count: int = 1
) -> PipelineConfig:
    """The grain pipeline for `split` ("train": shuffled, repeated, augmented; else one ordered
    pass, no augmentation). `batch_size` is global; each process reads its share."""
    train = split == "train"
    return PipelineConfig(
        cache_dir=cache_dir(config),
        split=split,
        batch_size=batch_size // process_count,
        seed=config.seed,
        shuffle=train,
        num_epochs=None if train else 1,
        workers=config.data.workers,
        on_error=config.data.on_error,
        limit=config.data.train_windows if train else 0,
        scenarios=config.data.train_scenarios if train else 0,
        # one process evaluates every window (the evaluator pads the last batch); several drop
        # the remainder so that every process feeds the same number of rows
        drop_remainder=train or process_count > 1,
        sample=SampleConfig(augment=train and config.data.augment),
    )


def check_batch_split(config: ml_collections.ConfigDict, mesh, processes: int) -> None:
    """Raises ConfigError unless the train batch (per micro-batch) and the evaluation batch split
    evenly over the processes and the mesh's data-parallel devices (all but `tensor`)."""
    shards = mesh.size // max(mesh.shape["tensor"], 1)
    micro = config.batch_size // config.optimizer.accumulation
    for key, rows in (("batch_size", micro), ("eval.batch_size", config.eval.batch_size)):
        total = config.batch_size if key == "batch_size" else rows
        if total % processes or rows % shards:
            what = " / optimizer.accumulation" if key == "batch_size" and micro != total else ""
            raise ConfigError(
                f"config key {key!r}: {total}{what} rows do not split over {processes} "
                f"process(es) and the {shards} data-parallel devices of mesh {dict(mesh.shape)}; "
                f"use a multiple of {math.lcm(shards, processes)}"
            )


def ensure_data(config: ml_collections.ConfigDict) -> str:
    """The cache folder of the config; for the synthetic source, builds it first if needed (under
    a file lock, so concurrent runs of a sweep build it once)."""
    directory = Path(cache_dir(config))
    if config.data.source == "cache":
        if not (directory / "manifest.json").exists():
            raise SystemExit(
                f"error: data.cache_dir {directory}: not a cache folder (build one with python -m str2_jax.data.cache)"
            )
        return str(directory)
    from str2_jax.data import cache

    settings = cache.Settings(
        source="synthetic",
        input=None,
        num_scenarios=config.data.synthetic_scenarios,
        seed=config.data.synthetic_seed,
        shards=8,
        val_fraction=0.1,
        on_error="raise",
    )
    directory.parent.mkdir(parents=True, exist_ok=True)
    with open(directory.parent / f".{directory.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        manifest = directory / "manifest.json"
        stale = False
        if not manifest.exists():
            print(f"building the synthetic cache {directory} ...", file=sys.stderr)
        else:  # a synthetic cache this function built, by older code: rebuilt, as it is derived
            built = json.loads(manifest.read_text()).get("settings", {})
            now = settings.identity()
            asked = [k for k in dataclasses.asdict(settings) if k in now]  # the settings proper
            # the same settings (the source among them): only the code's versions differ
            stale = built != now and all(built.get(k) == now[k] for k in asked)
            if stale:
                print(
                    f"{directory}: built by another version of the synthetic world or cache "
                    f"(world {built.get('synthetic_world', 1)}, package "
                    f"{built.get('package_version')}); rebuilding it",
                    file=sys.stderr,
                )
        cache.build(settings, directory, progress=False, overwrite=stale)
    return str(directory)


def verify_data(config: ml_collections.ConfigDict) -> None:
    """With `data.verify`, checks the cache's shards against the manifest's sha256 (reads every
    byte: catches damage anywhere, also in a shard's padding); raises ConfigError naming the shard."""
    if not config.data.verify:
        return
    from str2_jax.data.cache_source import CacheError, ScenarioCache

    try:
        ScenarioCache(cache_dir(config)).verify()
    except CacheError as e:
        raise ConfigError(f"data.verify: {e}") from None
