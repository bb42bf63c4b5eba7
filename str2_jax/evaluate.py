"""Open-loop evaluation of a checkpoint on a split of the config's data.

    python -m str2_jax.evaluate --config configs/tiny.py --checkpoint WORKDIR[/checkpoints[/STEP]] \\
        [--split val] [--batches 0] --out metrics.json [--config.key=value ...]

For every window of the split (in order, one pass, no augmentation), `generate` (the KV-cached
inference path) predicts the 8 s trajectory; `metrics.with_baselines` scores it beside the
constant-velocity floor and the log-replay ceiling. The teacher-forced validation loss (the paper's
test loss) is averaged over the same batches. Used by the train CLI for its periodic evaluation.

A model whose MoE was trained with the opt-in `capacity` strategy is generated dropless (its
capacity drops depend on how many tokens a call holds, so no cached decoding step could compute
the trained function); the report says so under `generate_moe_strategy`. Its teacher-forced loss
keeps the trained (per-sample) capacity. The synthetic cache a config names is built when missing.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np
from jax.experimental import multihost_utils

from str2_jax import checkpoint, cli, metrics, parallel
from str2_jax import config as cfg
from str2_jax.data import pipeline
from str2_jax.model import str2
from str2_jax.proposals import load_proposals


def pad_batch(batch: dict[str, np.ndarray], size: int) -> tuple[dict[str, np.ndarray], int]:
    """A short last batch padded to `size` rows by repeating its last row; and its real rows.
    (The padded rows' loss terms enter the mean loss of that batch only; their metrics are cut.)"""
    real = len(batch["target"])
    if real >= size or jax.process_count() > 1:
        return batch, real
    idx = np.minimum(np.arange(size), real - 1)
    return {k: np.asarray(v)[idx] for k, v in batch.items()}, real


def _gather_host(x: np.ndarray) -> np.ndarray:
    """Every process's rows of a host array, in process order (the global batch's row order)."""
    if jax.process_count() == 1:
        return x
    return np.concatenate(list(np.asarray(multihost_utils.process_allgather(x))))


def evaluate_batch(
    model: str2.ModelConfig, inference: str2.ModelConfig, params, batch, proposals
) -> tuple[dict, dict]:
    """(generate's outputs under `inference`, the teacher-forced loss parts under `model`, with
    their per-sample sums) of one batch, from one ViT pass: the context does not depend on the MoE
    strategy, the only field the two configs may differ in."""
    ctx = str2.context(model, params, batch)
    out = str2.generate(inference, params, batch, proposals=proposals, context=ctx)
    return out, loss_parts(model, params, batch, proposals, ctx)


def loss_parts(model: str2.ModelConfig, params, batch, proposals, context=None) -> dict:
    """The teacher-forced loss parts of one batch, with their per-sample sums."""
    return str2.loss(model, params, batch, proposals=proposals, context=context, per_sample=True)[1]


SPLIT_LOSS_BOOTSTRAP = 1000  # scenario resamples for the pooled loss's standard error


def split_loss(
    per_sample: dict[str, np.ndarray], scenario: np.ndarray, bootstrap: int = SPLIT_LOSS_BOOTSTRAP
) -> dict[str, Any]:
    """The teacher-forced loss pooled over a whole split (every valid step of every window weighs
    the same, m^2), and its standard error from a bootstrap over scenarios (windows of one scenario
    overlap in time, so they are resampled together).

    per_sample: the `str2.loss(..., per_sample=True)` sums and counts [n] of the split's windows;
    scenario: [n] their record ids. `fit` = trajectory_xy + key_points: the quantity scaling laws
    are fitted to (scaling/fit.py)."""
    ids, inverse = np.unique(scenario, return_inverse=True)
    sums = {k: np.bincount(inverse, weights=v, minlength=len(ids)) for k, v in per_sample.items()}

    def pooled(weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # [R, S] -> ([R], [R])
        traj = (weights @ sums["trajectory_xy_sum"]) / np.maximum(
            weights @ sums["trajectory_steps"], 1.0
        )
        kp = (weights @ sums["key_points_sum"]) / np.maximum(
            weights @ sums["key_points_count"], 1.0
        )
        return traj, kp

    traj, kp = pooled(np.ones((1, len(ids))))
    rng = np.random.default_rng(0)
    draws = rng.multinomial(len(ids), np.full(len(ids), 1.0 / len(ids)), size=bootstrap)
    bt, bk = pooled(draws.astype(np.float64))
    return {
        "trajectory_xy": float(traj[0]),
        "key_points": float(kp[0]),
        "fit": float(traj[0] + kp[0]),
        "fit_se": float(np.std(bt + bk, ddof=1)) if len(ids) > 1 else float("nan"),
        "trajectory_xy_se": float(np.std(bt, ddof=1)) if len(ids) > 1 else float("nan"),
        "scenarios": len(ids),
        "windows": len(scenario),
        "bootstrap": int(bootstrap),
    }


class Evaluator:
    """Jitted `generate` and loss for one model config on one mesh; `__call__` runs a split."""

    def __init__(
        self,
        model: str2.ModelConfig,
        mesh,
        batch_sharding,
        batch_size: int,
        proposals=None,
        generate_batches: int = 0,
    ):
        self.model, self.mesh, self.sharding = model, mesh, batch_sharding
        self.batch_size = batch_size  # global rows per batch; a short last batch is padded
        self.proposals = proposals
        self.generate_batches = generate_batches  # > 0: generate on the first ones only
        inference = str2.dropless_for_inference(model)
        self.generate_strategy = inference.moe_strategy
        if inference != model:
            print(
                f"note: model.moe_strategy={model.moe_strategy!r} drops tokens per call; generating "
                f"with moe_strategy={inference.moe_strategy!r} (the same parameters, no drops)",
                file=sys.stderr,
            )
        self._batch = parallel.on_mesh(
            jax.jit(lambda p, b, props: evaluate_batch(model, inference, p, b, props)), mesh
        )
        self._loss = parallel.on_mesh(
            jax.jit(lambda p, b, props: loss_parts(model, p, b, props)), mesh
        )

    def __call__(
        self, params, batches, ols_rate: str = "1hz", max_batches: int = 0
    ) -> dict[str, Any]:
        """Metrics of `params` over the host batches of an iterator (at most `max_batches`, 0: all).

        The teacher-forced loss covers every batch: "loss" averages the batch means, "split_loss"
        pools the windows (`split_loss`). The generated metrics cover the first
        `generate_batches` (0: all)."""
        keep: dict[str, list] = {k: [] for k in ("pred", "target", "valid", "scenario", "ego_past")}
        rows: dict[str, list] = {"scenario": []}
        losses: list[dict[str, float]] = []
        n = 0
        for batch in batches:
            batch, real = pad_batch(batch, self.batch_size)
            x = pipeline.model_inputs(batch, self.sharding)
            generating = not self.generate_batches or n < self.generate_batches
            if generating:
                out, parts = self._batch(params, x, self.proposals)
            else:
                parts = self._loss(params, x, self.proposals)
            per_sample = parts.pop("per_sample")
            losses.append({k: float(v) for k, v in parts.items() if np.ndim(v) == 0})
            for k in ("load_max_over_uniform", "load_entropy"):  # per layer [L]
                losses[-1].update({f"{k}/{i}": float(v) for i, v in enumerate(parts[k])})
            for k, v in per_sample.items():
                rows.setdefault(k, []).append(_gather_global(v)[:real])
            rows["scenario"].append(_gather_host(np.asarray(batch["record"]))[:real])
            if generating:
                keep["pred"].append(_gather_global(out["trajectory"])[:real])
                for key, name in (
                    ("target", "target"),
                    ("valid", "target_valid"),
                    ("scenario", "record"),
                    ("ego_past", "ego_past"),
                ):
                    keep[key].append(_gather_host(np.asarray(batch[name]))[:real])
            n += 1
            if max_batches and n >= max_batches:
                break
        if n == 0:
            raise ValueError(
                "the evaluation split gave no batch (fewer windows than the processes' batch rows?)"
            )
        a = {k: np.concatenate(v) for k, v in keep.items()}
        report = metrics.with_baselines(
            a["pred"], a["target"], a["valid"], a["scenario"], a["ego_past"], ols_rate
        )
        report["loss"] = {k: float(np.mean([d[k] for d in losses])) for k in losses[0]}
        r = {k: np.concatenate(v) for k, v in rows.items()}
        scenario = r.pop("scenario")
        report["split_loss"] = split_loss(r, scenario)
        report["batches"] = n
        report["generated_batches"] = len(keep["pred"])
        report["generate_moe_strategy"] = self.generate_strategy
        return report


def _gather_global(x: jax.Array) -> np.ndarray:
    """A global array's rows, on every process."""
    return np.asarray(multihost_utils.process_allgather(x, tiled=True))


def summary(report: dict[str, Any]) -> dict[str, float]:
    """The flat scalars of a report worth logging (val/... keys)."""
    m, cv = report["model"], report["constant_velocity"]
    out = {f"val/loss/{k}": v for k, v in report["loss"].items()}
    if "split_loss" in report:
        sl = report["split_loss"]
        out |= {"val/fit_loss": sl["fit"], "val/fit_loss_se": sl["fit_se"]}
    for k in ("ade_8s", "fde_8s", "ade_3s", "ahe_8s", "miss_rate", "ols"):
        out[f"val/{k}"] = m[k]
        out[f"val/cv_{k}"] = cv[k]
    return out


def _checkpoint_dir(path: Path) -> tuple[Path, int | None]:
    """A workdir, its checkpoints folder, or one step's folder -> (checkpoints folder, step)."""
    if (path / "checkpoints").is_dir():
        return path / "checkpoints", None
    if path.name.isdigit() and (path / "params").exists():
        return path.parent, int(path.name)
    return path, None


class Loaded(NamedTuple):
    model: str2.ModelConfig
    params: dict
    mesh: jax.sharding.Mesh
    folder: Path  # the checkpoints folder
    step: int


def load_checkpoint(config, path: str | Path) -> Loaded:
    """The model, parameters and mesh of a run config and a checkpoint (a workdir, its checkpoints
    folder, or one step's folder; the latest finished step unless named). Bad input raises
    SystemExit("error: ...") naming the folder, or the config key."""
    try:
        cfg.validate(config)
    except cfg.ConfigError as e:
        raise SystemExit(f"error: {e}") from e
    model = cfg.model_config(config)
    ckpt_dir, step = _checkpoint_dir(Path(path))
    if not ckpt_dir.is_dir():
        raise SystemExit(f"error: {path}: no such checkpoint folder")
    mngr = checkpoint.manager(ckpt_dir, read_only=True)
    step = mngr.latest_step() if step is None else step
    if step is None:
        raise SystemExit(f"error: {ckpt_dir}: no finished checkpoint in this folder")
    try:
        mesh = parallel.make_mesh(cfg.mesh_config(config))
        cfg.check_batch_split(config, mesh, jax.process_count())
    except (ValueError, cfg.ConfigError) as e:
        raise SystemExit(f"error: {e}") from e
    like = str2.abstract_params(model, mesh)
    try:
        params, _ = checkpoint.restore_params(mngr, step, like)
    except checkpoint.CheckpointMismatch as e:
        raise SystemExit(f"error: the checkpoint does not match the config: {e}") from e
    except checkpoint.CheckpointUnreadable as e:
        raise SystemExit(
            f"error: {e}; evaluate another with --checkpoint {ckpt_dir}/<step>"
        ) from None
    return Loaded(model, params, mesh, ckpt_dir, step)


def main(argv: list[str] | None = None) -> int:
    from absl import flags
    from ml_collections import config_flags

    config_flags.DEFINE_config_file("config", None, "training config file (configs/*.py)")
    flags.DEFINE_string("checkpoint", None, "workdir, its checkpoints/ folder, or checkpoints/STEP")
    flags.DEFINE_string("split", "val", "train | val | all")
    flags.DEFINE_integer("batches", 0, "at most this many batches (0: the whole split)")
    flags.DEFINE_string("out", None, "metrics JSON file to write")
    flags.mark_flags_as_required(["config", "checkpoint", "out"])

    def body() -> None:
        FLAGS = flags.FLAGS
        config = FLAGS.config
        model, params, mesh, ckpt_dir, step = load_checkpoint(config, FLAGS.checkpoint)
        from str2_jax.data.cache_source import WindowSource

        cfg.ensure_data(config)
        try:
            cfg.verify_data(config)
        except cfg.ConfigError as e:
            raise SystemExit(f"error: {e}") from None
        try:
            WindowSource(cfg.cache_dir(config), FLAGS.split)
        except Exception as e:
            raise SystemExit(f"error: {e}") from e
        pc = cfg.pipeline_config(config, FLAGS.split, config.eval.batch_size, jax.process_count())
        it = iter(pipeline.make_dataset(pc))
        evaluator = Evaluator(
            model,
            mesh,
            parallel.batch_sharding(mesh),
            config.eval.batch_size,
            load_proposals(config, model),
        )
        report = evaluator(params, it, config.eval.ols_rate, FLAGS.batches)
        report.update(checkpoint=str(ckpt_dir / str(step)), step=step, split=FLAGS.split)
        report["data"] = cfg.cache_dir(config)
        Path(FLAGS.out).parent.mkdir(parents=True, exist_ok=True)
        Path(FLAGS.out).write_text(json.dumps(report, indent=1, default=str))
        m, cv = report["model"], report["constant_velocity"]
        print(
            f"{FLAGS.split}: {m['samples']} samples of {m['scenarios']} scenarios | "
            f"model ADE8 {m['ade_8s']:.3f} m FDE8 {m['fde_8s']:.3f} m miss {m['miss_rate']:.3f} OLS {m['ols']:.3f} | "
            f"constant velocity ADE8 {cv['ade_8s']:.3f} m OLS {cv['ols']:.3f} -> {FLAGS.out}"
        )

    return cli.run(body, argv)


if __name__ == "__main__":
    sys.exit(main())
