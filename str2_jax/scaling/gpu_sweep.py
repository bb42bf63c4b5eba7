"""A scaling sweep inside one process, sized to a time budget: the one-GPU sweep of issue 14.

    python -m str2_jax.scaling.gpu_sweep --config configs/sweeps/gpu15.py --out DIR [--dry-run]

Steps, all within `budget_s` of wall time (start-up included):
1. the synthetic data, generated on every host core (the cache CLI's worker processes);
2. each size's train step timed (vmapped over its members where it has several);
3. the budgets: three compute budgets C/4, C/2, C (FLOPs per member), with the largest C whose
   training fits what time is left (minus an evaluation reserve); each size trains
   C / (FLOPs per sample x batch) steps of WSD, and its C/4 and C/2 points are cooldown
   branches of the C run (the stable-phase state kept in memory, so the three budgets cost
   1 + cooldown_fraction x (1/4 + 1/2) runs);
4. the small sizes (`vmap_sizes`) train as one `jax.vmap` over seeds x lrs: one compiled step
   updates every member on the same batch, each with its own parameters, moments and peak lr;
5. every point evaluated on the validation split (the pooled trajectory_xy + key_points, with
   its scenario-bootstrap SE), written as results.jsonl lines of the sweep's format, then the
   fits: L(N) at C and the IsoFLOP profiles over the three budgets.

Writes DIR/results.jsonl, DIR/timing.json, DIR/fit_L_N.json, DIR/isoflop.json. `--dry-run`
shrinks everything (2 sizes, tiny data, a 60 s budget) to prove the path on a CPU.

Generation is left out to keep the 8 minutes for training, so the `sane` flag's ADE test cannot
pass: the L(N) fit takes every point (`--all-points`) and its JSON lists each point's flags, the
past-the-drop one included. Branches continue on the batches after the full run's, not on the
ones the full run saw at their steps (fresh data: the same distribution, not the same bits).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from str2_jax import cli, optim
from str2_jax import config as cfg
from str2_jax.data import pipeline
from str2_jax.evaluate import pad_batch, split_loss
from str2_jax.model import counting, sizes, str2
from str2_jax.scaling import convergence


def members(config: ml_collections.ConfigDict, size: str) -> list[tuple[int, float]]:
    """(seed, peak lr) of each member of a size: seeds x lrs for the vmapped sizes, else one."""
    lr = rule_lr(config, size)
    if size in config.vmap_sizes:
        return [(s, lr * f) for s in config.seeds for f in config.lr_factors]
    return [(config.seeds[0], lr)]


def rule_lr(config: ml_collections.ConfigDict, size: str) -> float:
    a, b = config.lr_rule
    return float(np.exp(a) * sizes.get(size).d_model ** b)


def wsd_fraction(count, total, warmup, cooldown_fraction, end_ratio):
    """The WSD lr as a fraction of the peak at optimizer step `count` of a `total`-step run
    (traced: one compiled step serves every length), as optim.wsd."""
    t0 = jnp.maximum(total - jnp.round(cooldown_fraction * total), warmup)
    length = jnp.maximum(total - t0, 1)
    warm = jnp.where(warmup > 0, count / jnp.maximum(warmup, 1), 1.0)
    cool = 1.0 - (1.0 - end_ratio) * jnp.clip((count - t0) / length, 0.0, 1.0)
    return jnp.where(count < warmup, warm, jnp.where(count < t0, 1.0, cool))


def make_step(model: str2.ModelConfig, opt: ml_collections.ConfigDict):
    """(step, init): step(params, opt_state, lr [M], total, warmup, batch) -> (params, opt_state,
    scalars), vmapped over the members' params, moments and lrs and jitted (the run length and
    the warm-up are traced: one compiled step serves every budget of a size); init(seeds [M])."""

    def tx(lr, total, warmup):
        def schedule(count):
            return lr * wsd_fraction(count, total, warmup, opt.cooldown_fraction, opt.end_lr_ratio)

        return optim.make(opt, 0, lr=schedule)

    def one(params, opt_state, lr, total, warmup, batch):
        (_, parts), grads = jax.value_and_grad(lambda p: str2.loss(model, p, batch), has_aux=True)(
            params
        )
        updates, opt_state = tx(lr, total, warmup).update(grads, opt_state, params)
        params = str2.update_router_bias(
            model, optax.apply_updates(params, updates), parts["expert_load"]
        )
        keys = ("trajectory_xy", "key_points", "total", "dropped_fraction")
        return params, opt_state, {k: parts[k] for k in keys}

    def init(seed):
        params = str2.init(model, jax.random.key(seed))
        return params, tx(1.0, 1, 0).init(params)

    step = jax.jit(jax.vmap(one, in_axes=(0, 0, 0, None, None, None)), donate_argnums=(0, 1))
    return step, jax.jit(jax.vmap(init))


def make_eval(model: str2.ModelConfig):
    per_member = jax.vmap(
        lambda p, b: str2.loss(model, p, b, per_sample=True)[1]["per_sample"], in_axes=(0, None)
    )
    return jax.jit(per_member)


def evaluate(eval_fn, params, val_batches) -> list[dict[str, Any]]:
    """Each member's pooled validation loss (evaluate.split_loss) over the host batches."""
    sums: dict[str, list] = {}
    scenario = []
    size = len(val_batches[0]["target"])
    for batch in val_batches:
        # a short last batch padded to the others' rows (one compiled shape), the padding cut
        padded, real = pad_batch(batch, size)
        out = eval_fn(params, {k: padded[k] for k in pipeline.MODEL_KEYS})
        for k, v in out.items():
            sums.setdefault(k, []).append(np.asarray(v)[:, :real])  # [M, B]
        scenario.append(np.asarray(batch["record"])[:real])
    scenario = np.concatenate(scenario)
    stacked = {k: np.concatenate(v, axis=1) for k, v in sums.items()}
    m = next(iter(stacked.values())).shape[0]
    return [split_loss({k: v[i] for k, v in stacked.items()}, scenario, 200) for i in range(m)]


def check_cache(config: ml_collections.ConfigDict, directory: Path) -> None:
    """Raises ValueError if `directory` holds a cache of other settings than the sweep's (it would
    be reused: `build_data` keeps a finished cache)."""
    manifest = directory / "manifest.json"
    if not manifest.exists():
        return
    settings = json.loads(manifest.read_text()).get("settings", {})
    wanted = {"num_scenarios": config.scenarios, "val_fraction": config.val_fraction}
    found = {k: settings.get(k) for k in wanted}
    if found != wanted:
        raise ValueError(
            f"{directory}: a cache of other settings is there ({found}; this sweep wants "
            f"{wanted}): remove it or give another --cache"
        )


def build_data(config: ml_collections.ConfigDict, directory: Path) -> str:
    """The synthetic cache in `directory`, built by the cache CLI's worker processes on the host's
    cores (up to 16; in this process when `config.data_workers` is 0, as the dry run does); one
    already there is reused."""
    if (directory / "manifest.json").exists():
        return str(directory)
    if not config.data_workers:
        from str2_jax.data import cache

        settings = cache.Settings(
            "synthetic", None, config.scenarios, 0, 8, config.val_fraction, "raise"
        )
        cache.build(settings, directory, progress=False)
        return str(directory)
    cmd = [
        sys.executable, "-m", "str2_jax.data.cache", "--source", "synthetic",
        "--num-scenarios", str(config.scenarios), "--seed", "0", "--val-fraction",
        str(config.val_fraction), "--output", str(directory), "--no-progress",
        "--workers", str(config.data_workers),
    ]  # fmt: skip
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return str(directory)


def sweep(
    config: ml_collections.ConfigDict, out: Path, started: float, cache_dir: Path
) -> dict[str, Any]:
    """cache_dir: where the synthetic cache is built (or found)."""
    out.mkdir(parents=True, exist_ok=True)
    cache = build_data(config, cache_dir)
    opt = cfg.base().optimizer
    opt.cooldown_fraction, opt.end_lr_ratio, opt.warmup_steps = config.cooldown_fraction, 0.0, 0
    batch = config.batch_size
    train_cfg = pipeline.PipelineConfig(cache, batch_size=batch, workers=config.workers)
    val_cfg = pipeline.PipelineConfig(
        cache, "val", batch_size=config.eval_batch_size, shuffle=False, num_epochs=1,
        drop_remainder=False,
    )  # fmt: skip
    from str2_jax.data.cache_source import WindowSource

    train_windows = len(WindowSource(cache, "train"))
    timing: dict[str, Any] = {
        "data_s": time.perf_counter() - started,
        "train_windows": train_windows,
        "sizes": {},
    }
    compiled = {}
    for size in config.sizes:
        model = sizes.get(size, patch=config.patch, **config.model_overrides.to_dict())
        m = len(members(config, size))
        step, init = make_step(model, opt)
        params, opt_state = init(jnp.arange(m))
        lrs, b = jnp.ones(m), str2.example_batch(model, batch)
        t = time.perf_counter()
        params, opt_state, s = step(params, opt_state, lrs, 100, 0, b)
        jax.block_until_ready(s["total"])
        first = time.perf_counter() - t
        t = time.perf_counter()
        for _ in range(config.timing_steps):
            params, opt_state, s = step(params, opt_state, lrs, 100, 0, b)
        jax.block_until_ready(s["total"])
        step_s = (time.perf_counter() - t) / config.timing_steps
        fps = counting.flops_per_sample(model)["forward_backward"]
        timing["sizes"][size] = {"members": m, "compile_s": first, "step_s": step_s}
        compiled[size] = (model, step, init, make_eval(model), step_s, fps)
    # the largest C (FLOPs per member) whose training fits: sum over sizes of
    # (1 + cooldown x 3/4) x C / (fps x batch) x step_s = time left
    left = config.budget_s - (time.perf_counter() - started) - config.eval_reserve_s
    cost_per_flop = sum(st / (fps * batch) for (_, _, _, _, st, fps) in compiled.values())
    scale = 1.0 + config.cooldown_fraction * 0.75
    c_max = max(left, 1.0) / (scale * cost_per_flop)
    timing["compute_flops"] = c_max
    rows = []
    val_batches = list(iter(pipeline.make_dataset(val_cfg, 0, 1)))
    for size, (model, step, init, eval_fn, _, fps) in compiled.items():
        mem = members(config, size)
        total = min(max(int(c_max / (fps * batch)), config.min_steps), config.max_steps)
        warmup = min(config.warmup_cap, round(config.warmup_fraction * total))
        params, opt_state = init(jnp.array([s for s, _ in mem]))
        lrs = jnp.array([lr for _, lr in mem])
        budgets = {total // 4: None, total // 2: None, total: None}
        starts = {b - round(config.cooldown_fraction * b): b for b in budgets if b != total}
        kept, curve = {}, []
        it = iter(pipeline.make_dataset(train_cfg, 0, 1))
        for i in range(1, total + 1):
            host = next(it)
            params, opt_state, s = step(
                params, opt_state, lrs, total, warmup, {k: host[k] for k in pipeline.MODEL_KEYS}
            )
            if i % config.log_every == 0:
                curve.append([i, np.asarray(s["trajectory_xy"] + s["key_points"]).tolist()])
            if i in starts:  # a stable-phase state: the branch of budget starts[i] starts here
                kept[starts[i]] = (
                    jax.tree.map(jnp.copy, params),
                    jax.tree.map(jnp.copy, opt_state),
                    i,
                    s,
                )
        budgets[total] = (params, curve, s)
        for b, (p0, o0, i0, sb) in kept.items():
            p, o = p0, o0
            for _ in range(i0, b):
                host = next(it)
                p, o, sb = step(p, o, lrs, b, warmup, {k: host[k] for k in pipeline.MODEL_KEYS})
            budgets[b] = (p, [c for c in curve if c[0] <= i0], sb)
        if hasattr(it, "close"):
            it.close()
        n = counting.counts(model)
        for b, (p, cv, s_end) in sorted(budgets.items()):
            losses = evaluate(eval_fn, p, val_batches)
            for j, ((seed, lr), sl) in enumerate(zip(mem, losses, strict=True)):
                rec = {
                    "run_id": f"{size}_s{seed}_lr{lr:.3g}" + ("" if b == total else f"_b{b}"),
                    "size": size,
                    "status": "ok",
                    "n_params_total": n["total"],
                    "n_params_active": n["active"],
                    "n_params_nonembed": n["nonembed"],
                    "d_model": model.d_model,
                    "d_samples": b * batch,
                    "budget_samples": b * batch,
                    "epochs": b * batch / train_windows,
                    "steps": b,
                    "seed": seed,
                    "lr": lr,
                    "parent": "" if b == total else f"{size}_s{seed}_lr{lr:.3g}",
                    "compute_flops": b * batch * fps,
                    "warmup_steps": warmup,
                    "loss_kind": "fit",
                    "val_loss": sl["fit"],
                    "val_loss_se": sl["fit_se"] if np.isfinite(sl["fit_se"]) else None,
                    "val_trajectory_xy": sl["trajectory_xy"],
                    "val_curve": [[b, sl["fit"]]],
                    "train_curve": [[c[0], c[1][j]] for c in cv],
                    "dropped_fraction": float(np.max(np.asarray(s_end["dropped_fraction"]))),
                    # no generation here: the ADE gate of the sane flag is not measured
                    "val_ade": None,
                    "val_cv_ade": None,
                }
                rec["flags"] = convergence.point_flags(rec)
                rows.append(rec)
    timing["total_s"] = time.perf_counter() - started
    return {"rows": rows, "timing": timing}


def load_config(path: str, dry_run: bool = False) -> ml_collections.ConfigDict:
    """A sweep file's get_config("dry-run" or "")."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("sweep_config", path)
    if spec is None or spec.loader is None:
        raise ValueError(f"{path}: not a Python config file")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.get_config("dry-run" if dry_run else "")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m str2_jax.scaling.gpu_sweep", description=__doc__.split("\n\n")[0]
    )
    p.add_argument(
        "--config", required=True, help="a sweep file with get_config() (configs/sweeps/gpu15.py)"
    )
    p.add_argument("--out", default=os.environ.get("OUT"), help="output folder (default: $OUT)")
    p.add_argument("--dry-run", action="store_true", help="tiny sizes, data and budget (CPU)")
    p.add_argument(
        "--budget-s",
        type=float,
        help="seconds for the whole run, start-up included (default: the config's budget_s)",
    )
    p.add_argument(
        "--cache",
        help="where to build (or find) the synthetic cache (default: OUT/cache; elsewhere keeps "
        "it out of the results)",
    )
    p.add_argument("--verbose", action="store_true", help=cli.VERBOSE_HELP)
    a = p.parse_args(argv)
    started = time.perf_counter()
    if not a.out:
        p.error("--out (or $OUT) is required")
    try:
        config = load_config(a.config, a.dry_run)
    except (OSError, ValueError) as e:
        return cli.bad_input(e, a.verbose)
    if a.budget_s is not None:
        if not a.budget_s > config.eval_reserve_s:
            p.error(
                f"--budget-s {a.budget_s:g}: must exceed the config's eval_reserve_s ({config.eval_reserve_s:g})"
            )
        config.budget_s = a.budget_s
    out = Path(a.out)
    cache_dir = Path(a.cache) if a.cache else out / "cache"
    try:
        check_cache(config, cache_dir)
    except (OSError, ValueError) as e:
        return cli.bad_input(e, a.verbose)
    result = sweep(config, out, started, cache_dir)
    with (out / "results.jsonl").open("w") as f:
        for r in result["rows"]:
            f.write(json.dumps(r) + "\n")
    result["timing"]["device"] = str(jax.devices()[0].device_kind)
    result["timing"]["lr_rule"] = {"a_b": list(config.lr_rule), "source": config.lr_rule_source}
    (out / "timing.json").write_text(json.dumps(result["timing"], indent=1))
    from str2_jax.scaling import fit

    codes = [
        fit.main(["--results", str(out / "results.jsonl"), "--law", "L_N", "--out", str(out / "fit_L_N.json"), "--all-points", "--quiet", "--bootstrap", "100"]),
        fit.main(["--results", str(out / "results.jsonl"), "--law", "isoflop", "--out", str(out / "isoflop.json")]),
    ]  # fmt: skip
    t = result["timing"]
    print(f"{len(result['rows'])} points in {t['total_s']:.0f} s on {t['device']} -> {out}")
    return 0 if all(c == 0 for c in codes) else 1


if __name__ == "__main__":
    sys.exit(main())
