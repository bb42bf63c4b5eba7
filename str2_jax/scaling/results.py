"""A sweep point's line in results.jsonl: what `collect` gathers from a finished run (its counts,
D in windows and scenarios, its validation and training curves, the chosen loss and its per-point
convergence flags), and the file's reading and appending (under a file lock: points finish in
parallel).
"""

from __future__ import annotations

import fcntl
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import ml_collections

from str2_jax.model import counting

if TYPE_CHECKING:
    from str2_jax.scaling.sweep import Point


def read_results(path: Path) -> dict[str, dict]:
    """run_id -> its last line."""
    out = {}
    if path.exists():
        for line in path.read_text().splitlines():
            if line.strip():
                r = json.loads(line)
                out[r["run_id"]] = r
    return out


def append_result(path: Path, record: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        f.write(json.dumps(record) + "\n")


def collect(sweep: ml_collections.ConfigDict, p: Point, returncode: int, stderr: str) -> dict:
    """The results line of a finished (or failed) point: its counts, D in windows and scenarios,
    its validation curve and chosen loss, its training curve (a branch's begins with its
    parent's) and its per-point convergence flags (scaling/convergence.py)."""
    from str2_jax.model import sizes
    from str2_jax.scaling import convergence

    runs = Path(sweep.directory) / "runs"
    workdir = runs / p.run_id
    model = sizes.get(p.size)
    n = counting.counts(model)
    rec: dict[str, Any] = {
        "run_id": p.run_id,
        "size": p.size,
        "n_params_total": n["total"],
        "n_params_active": n["active"],
        "n_params_nonembed": n["nonembed"],
        "d_samples": p.d,
        "d_unit": sweep.get("d_unit", "windows"),
        "steps": p.steps,
        "seed": p.seed,
        "budget_samples": p.steps * sweep.batch_size,
        "parent": p.parent_id,
        "branch_step": p.branch_step,
        "d_model": model.d_model,
        "compute_flops": p.steps
        * sweep.batch_size
        * counting.flops_per_sample(model)["forward_backward"],
        "workdir": str(workdir),
    }
    train, evals = _records(workdir / "metrics.jsonl")
    if p.branch_step:
        parent_train, _ = _records(runs / p.parent_id / "metrics.jsonl")
        train = [r for r in parent_train if r["step"] <= p.branch_step] + train
    if returncode != 0 or not evals:
        rec.update(status="failed", returncode=returncode, error=stderr[-2000:])
        return rec
    config_file = workdir / "config.json"
    if config_file.exists():
        rec["config"] = json.loads(config_file.read_text())
        rec.update(data_counts(rec["config"]))
    if not p.d and rec.get("d_windows"):
        rec["d_samples"] = rec["d_windows"] if rec["d_unit"] == "windows" else rec["d_scenarios"]
    if rec.get("d_windows"):
        rec["epochs"] = rec["budget_samples"] / rec["d_windows"]
    rec["d_tokens"] = rec.get("d_windows", p.d) * model.seq_len
    key = "val/fit_loss" if sweep.get("loss", "fit") == "fit" else "val/loss/trajectory_xy"
    best = min(evals, key=lambda r: r[key])
    rec.update(
        status="ok",
        loss_kind=sweep.get("loss", "fit"),
        val_loss=best[key],
        val_loss_se=best.get("val/fit_loss_se") if key == "val/fit_loss" else None,
        val_loss_step=best["step"],
        val_trajectory_xy=best["val/loss/trajectory_xy"],
        val_ade=best["val/ade_8s"],
        val_fde=best["val/fde_8s"],
        val_ols=best.get("val/ols"),
        val_cv_ade=best["val/cv_ade_8s"],
        val_curve=[[r["step"], r[key]] for r in evals],
        train_curve=[
            [r["step"], r["trajectory_xy"] + r["key_points"]]
            for r in train
            if "trajectory_xy" in r and "key_points" in r
        ],
        dropped_fraction=max((r.get("dropped_fraction", 0.0) for r in train), default=0.0),
        warmup_steps=(rec.get("config") or {}).get("optimizer", {}).get("warmup_steps"),
        lr=(rec.get("config") or {}).get("optimizer", {}).get("lr"),
    )
    rec["flags"] = convergence.point_flags(rec)
    return rec


def _records(log: Path) -> tuple[list[dict], list[dict]]:
    """(train records, eval records) of a metrics.jsonl."""
    train, evals = [], []
    if log.exists():
        for line in log.read_text().splitlines():
            r = json.loads(line)
            (evals if r["kind"] == "eval" else train).append(r)
    return train, evals


def data_counts(config: dict) -> dict[str, int]:
    """The training windows and scenarios a run's config trains on."""
    from str2_jax import config as cfg
    from str2_jax.data.cache_source import WindowSource

    c = ml_collections.ConfigDict(config)
    try:
        source = WindowSource(
            cfg.cache_dir(c), "train", scenarios=int(c.data.get("train_scenarios", 0))
        )
    except Exception:  # the cache is gone: the counts are unknown, not wrong
        return {}
    windows = int(c.data.train_windows) or len(source)
    scenarios = (
        len(set(source.records.tolist()))
        if not c.data.train_windows
        else len(set(source.records[_window_subset(len(source), windows)].tolist()))
    )
    return {"d_windows": windows, "d_scenarios": scenarios}


def _window_subset(n: int, k: int) -> list[int]:
    """The indices `data.train_windows = k` keeps of n windows (the pipeline's own subset)."""
    import grain

    from str2_jax.data.pipeline import fixed_subset

    ds = fixed_subset(grain.MapDataset.range(n), k)
    return [ds[i] for i in range(k)]
