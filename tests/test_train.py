"""The train and evaluate CLIs: exact resume after SIGKILL, SIGTERM, the NaN guard, config errors,
restoring onto another mesh, gradient accumulation, the schedule."""

import dataclasses
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import pytest

from str2_jax import checkpoint, optim, parallel, train
from str2_jax import config as cfg
from str2_jax.data.cache_source import WindowSource
from str2_jax.model import str2

sys.path.insert(0, str(Path(__file__).parent / "helpers"))
import faults

ROOT = Path(__file__).resolve().parents[1]
TINY = str(ROOT / "configs" / "tiny.py")
# a schedule that does not depend on `steps`: every tiny run below compiles the same train step,
# which XLA's persistent cache (conftest) then compiles once for all of them
SAME_PROGRAM = {"optimizer.warmup_steps": 0, "optimizer.restart_period": 1000}


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> str:
    """A 24-scenario synthetic cache, built the way the train CLI builds it."""
    c = cfg.base()
    c.data.cache_dir = str(tmp_path_factory.mktemp("data") / "synthetic")
    c.data.synthetic_scenarios = 24
    return cfg.ensure_data(c)


def overrides(cache: str, **kw) -> list[str]:
    base = {
        "data.cache_dir": cache,
        "data.synthetic_scenarios": 24,
        "steps": 6,
        "checkpoint.every": 2,
        "eval.every": -1,
        "log.every": 1,
        "log.progress": False,
        **SAME_PROGRAM,
    }
    base.update(kw)
    return [f"--config.{k}={v}" for k, v in base.items()]


def env() -> dict:
    return faults.env(1)


def cli(module: str, *args) -> list[str]:
    return [sys.executable, "-m", module, *args]


def run(workdir, cache, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(
        cli("str2_jax.train", "--config", TINY, "--workdir", str(workdir), *overrides(cache, **kw)),
        env=env(),
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )


def final_params(workdir: Path) -> dict[str, np.ndarray]:
    mngr = checkpoint.manager(workdir / "checkpoints", read_only=True)
    step = mngr.latest_step()
    meta = mngr.item_metadata(step)["params"]
    r = mngr.restore(
        step,
        args=checkpoint.ocp.args.Composite(
            params=checkpoint.ocp.args.StandardRestore(
                jax.tree.map(lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype), meta)
            )
        ),
    )
    mngr.close()
    return {
        jax.tree_util.keystr(k): np.asarray(v)
        for k, v in jax.tree_util.tree_leaves_with_path(r["params"])
    }, step


def wait_for(pred, proc, timeout=300):
    t = time.time()
    while not pred():
        assert proc.poll() is None, proc.communicate()
        assert time.time() - t < timeout, "timed out"
        time.sleep(0.05)


def test_resume_after_sigkill_is_exact(cache, tmp_path):
    """SIGKILL once checkpoint 2 exists (somewhere in steps 3-4, an async save of 4 among the
    moments), resume: every item of the final checkpoint (parameters, optimizer state, step, rng,
    the data iterator's state, meta) equals an uninterrupted run's, bit for bit. bench/
    fault_bench.py does this at 20 moments drawn from a seed."""
    ref = run(tmp_path / "ref", cache, **{"log.peak_flops": 1e9})  # a peak: the run logs its mfu
    assert ref.returncode == 0, ref.stderr
    logged = [json.loads(x) for x in (tmp_path / "ref/metrics.jsonl").read_text().splitlines()]
    assert all(r["mfu"] == pytest.approx(r["model_flops_per_s"] / 1e9) for r in logged)  # 1 device

    workdir = tmp_path / "killed"
    cmd = cli("str2_jax.train", "--config", TINY, "--workdir", str(workdir), *overrides(cache))
    proc = subprocess.Popen(
        cmd, env=env(), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    wait_for(lambda: (workdir / "checkpoints" / "2").is_dir(), proc)
    proc.send_signal(signal.SIGKILL)  # somewhere in steps 3 ... 4
    proc.wait()
    again = run(workdir, cache)
    assert again.returncode == 0, again.stderr
    assert "resumed from" in again.stderr
    (step_ref, want), (step, got) = (
        faults.checkpoint_items(tmp_path / "ref"),
        faults.checkpoint_items(workdir),
    )
    assert step_ref == step == 6
    assert faults.differences(want, got) == []
    assert (
        len([k for k in got if k.startswith("opt_state")]) > 10
        and "data/process_0-of-1.json" in got
    )
    # the metrics log holds each step once, in order
    records = [json.loads(x) for x in (workdir / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == list(range(1, 7))
    assert all(r["data_skipped_windows"] == 0 for r in records)  # a clean cache skips nothing
    assert not any("mfu" in r for r in records)  # a CPU has no known peak
    assert list((workdir / "tensorboard").iterdir())
    assert json.loads((workdir / "config.json").read_text())["steps"] == 6

    # evaluate the finished run; a model that does not fit the checkpoint is refused by name
    out = tmp_path / "metrics.json"
    ok = evaluate(workdir, out, cache, "--batches", "2")
    assert ok.returncode == 0, ok.stderr
    report = json.loads(out.read_text())
    assert report["step"] == 6
    # every window of the split, up to 2 batches (a short last batch is padded, then cut)
    assert report["model"]["samples"] == min(16, len(WindowSource(cache, "val")))
    assert report["log_replay"]["ade_8s"] == 0.0
    assert report["constant_velocity"]["ade_8s"] > 0
    bad = evaluate(workdir, out, cache, "--config.model.mlp=128", "--config.model_name=custom")
    assert bad.returncode != 0
    assert "does not match the config" in bad.stderr, bad.stderr
    want_msg = "['backbone']['blocks'][0]['moe']['w_down'] has shape (8, 64, 32)"
    assert want_msg in bad.stderr, bad.stderr
    missing = evaluate(tmp_path / "nothing", out, cache)
    assert missing.returncode != 0 and "no such checkpoint" in missing.stderr
    # a synthetic cache the config names but nobody built is built first; a capacity-trained MoE
    # is generated dropless, and the report says so
    fresh = str(tmp_path / "fresh-cache")
    built = evaluate(workdir, out, fresh, "--batches", "1", "--config.model.moe_strategy=capacity")
    assert built.returncode == 0, built.stderr
    assert (Path(fresh) / "manifest.json").exists()
    assert "generating with moe_strategy='dropless'" in built.stderr
    assert json.loads(out.read_text())["generate_moe_strategy"] == "dropless"


def evaluate(checkpoint_dir, out, cache, *extra) -> subprocess.CompletedProcess:
    return subprocess.run(
        cli(
            "str2_jax.evaluate",
            "--config",
            TINY,
            "--checkpoint",
            str(checkpoint_dir),
            "--out",
            str(out),
            *overrides(cache),
            *extra,
        ),
        env=env(),
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_sigterm_saves_and_exits_cleanly(cache, tmp_path):
    workdir = tmp_path / "term"
    cmd = cli(
        "str2_jax.train",
        "--config",
        TINY,
        "--workdir",
        str(workdir),
        *overrides(cache, steps=1000, **{"checkpoint.every": 500}),
    )
    proc = subprocess.Popen(
        cmd, env=env(), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    log = workdir / "metrics.jsonl"
    wait_for(lambda: log.exists() and len(log.read_text().splitlines()) >= 3, proc)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    last = json.loads(log.read_text().splitlines()[-1])["step"]
    assert f"stopped at step {last} (SIGTERM), saved; rerun the same command to resume" in err
    assert "done:" not in out
    mngr = checkpoint.manager(workdir / "checkpoints", read_only=True)
    assert mngr.latest_step() == last  # saved at the step it stopped on, not at a periodic one
    assert 3 <= last < 500


def test_not_finite_loss_stops_and_keeps_the_last_good_checkpoint(cache, tmp_path):
    workdir = tmp_path / "nan"
    r = run(
        workdir,
        cache,
        **{"optimizer.lr": 1e30, "optimizer.warmup_steps": 0, "checkpoint.every": 1, "steps": 20},
    )
    assert r.returncode == train.EXIT_NOT_FINITE, r.stderr
    assert "not finite" in r.stderr
    params, step = final_params(workdir)
    assert 1 <= step < 20
    assert all(np.isfinite(v).all() for v in params.values())
    assert f"checkpoints/{step}" in r.stderr


def test_config_errors_name_the_key(cache, tmp_path):
    typo = run(tmp_path / "typo", cache, **{"optimizer.lrr": 1.0})
    assert typo.returncode == 2 and "Traceback" not in typo.stderr
    assert (
        typo.stderr.strip().splitlines()[-1]
        == 'error: \'lrr\'; Did you mean "lr" instead of "lrr"?'
    )
    for config, said in (
        (str(ROOT / "configs" / "ladder.py") + ":ladder-9", "unknown model size 'ladder-9'"),
        (str(tmp_path / "nope.py"), "nope.py: no such config file"),
    ):
        r = subprocess.run(
            cli("str2_jax.train", "--config", config, "--workdir", str(tmp_path / "w")),
            env=env(),
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert r.returncode == 2 and "Traceback" not in r.stderr and said in r.stderr, r.stderr
    bad = run(tmp_path / "acc", cache, **{"optimizer.accumulation": 3})
    assert bad.returncode == 2 and "optimizer.accumulation" in bad.stderr

    c = cfg.base()
    c.optimizer.warmup = 3  # a key the schema does not have
    with pytest.raises(cfg.ConfigError, match=r"did you mean 'optimizer\.warmup_steps'"):
        cfg.validate(c)
    d = cfg.base().to_dict()
    d["steps"] = "many"  # a config file built without base()
    c = ml_collections.ConfigDict(d)
    with pytest.raises(cfg.ConfigError, match="'steps' is str"):
        cfg.validate(c)
    c = cfg.base("ladder-0", sequence="cpks")
    with pytest.raises(cfg.ConfigError, match="proposals_path"):
        cfg.validate(c)
    c = cfg.base()
    c.model.heads = 3
    with pytest.raises(cfg.ConfigError, match="heads"):
        cfg.validate(c)
    # a mesh this machine cannot make: one line, exit 2, and no workdir left behind
    mesh = run(tmp_path / "mesh", cache, **{"mesh.expert": 2})
    assert mesh.returncode == 2 and "config section 'mesh'" in mesh.stderr, mesh.stderr
    assert "Traceback" not in mesh.stderr and not (tmp_path / "mesh").exists()
    # a cache without validation windows is refused before the first step, when the run evaluates
    from str2_jax.data import cache as cache_lib

    no_val = tmp_path / "no-val"
    cache_lib.build(
        cache_lib.Settings("synthetic", None, 4, 0, 2, 0.0, "raise"), no_val, progress=False
    )
    c = cfg.base()
    c.data.source, c.data.cache_dir = "cache", str(no_val)
    with pytest.raises(cfg.ConfigError, match=r"'val' split has no windows.*eval\.every=-1"):
        train.train(c, tmp_path / "no-val-run")
    assert not (tmp_path / "no-val-run").exists()
    # data.verify finds damage anywhere in a shard (here its last byte) before anything runs
    import shutil

    damaged = tmp_path / "damaged-cache"
    shutil.copytree(cache, damaged)
    shard = sorted(damaged.glob("*.array_record"))[0]
    data = bytearray(shard.read_bytes())
    data[-1] ^= 0xFF
    shard.write_bytes(bytes(data))
    c = cfg.base()
    c.data.source, c.data.cache_dir, c.data.verify = "cache", str(damaged), True
    with pytest.raises(cfg.ConfigError, match=r"data.verify: .*array_record: contents differ"):
        cfg.verify_data(c)
    # an evaluation batch the mesh cannot split is refused before anything runs
    c = cfg.base()
    c.eval.batch_size = 12
    with pytest.raises(cfg.ConfigError, match=r"'eval.batch_size': 12 rows do not split .* 8"):
        train.train(c, tmp_path / "eval-split")
    assert not (tmp_path / "eval-split").exists()


@pytest.mark.parametrize(
    "name,arg",
    [
        ("tiny", None),
        ("ladder", None),
        ("ladder", "ladder-6"),
        ("paper", None),
        ("paper", "size=moe-100m,sequence=cpks"),
        ("paper", "moe-800m"),
        ("paper", "size=moe-800m,sequence=cpks"),
        ("paper", "size=moe-1b"),
        ("torch_ref", None),
    ],
)
def test_shipped_configs_validate(name, arg):
    from ml_collections import config_flags

    module = config_flags.config_flags._LoadConfigModule(name, str(ROOT / "configs" / f"{name}.py"))
    c = module.get_config() if arg is None else module.get_config(arg)
    cfg.validate(c)
    if name == "paper":
        assert c.model.dtype == "bfloat16" and c.optimizer.weight_decay == 0.01
        assert c.model.sequence == ("cpks" if "cpks" in (arg or "") else "cks")
        assert c.model_name == cfg.parse_arg(arg, size="moe-100m", sequence="cks").size


def test_config_arguments_and_model_names_are_checked():
    assert cfg.parse_arg("moe-1b", size="a", sequence="cks").to_dict() == {
        "size": "moe-1b",
        "sequence": "cks",
    }
    with pytest.raises(cfg.ConfigError, match="'depth' is not one of"):
        cfg.parse_arg("depth=3", size="a")
    c = cfg.base("ladder-2")
    c.model_name = "moe-1b"  # a name that does not describe the model section
    with pytest.raises(cfg.ConfigError, match="'model_name': 'moe-1b' does not describe"):
        cfg.validate(c)
    c.model_name = "custom"
    cfg.validate(c)


def _tiny_model():
    return str2.ModelConfig(image=32, proposals=16, balance_coef=0.0)


def test_restore_onto_a_different_mesh(tmp_path):
    model = _tiny_model()
    tx = optim.make(cfg.base().optimizer, 10)
    mesh_a = parallel.make_mesh(parallel.MeshConfig(data=8))
    state = train.init_state(model, tx, 0, mesh_a)
    state["params"] = jax.tree.map(lambda x: x + 0.5, state["params"])
    mngr = checkpoint.manager(tmp_path / "ck")
    checkpoint.save(mngr, 4, state, {"pos": 3}, {"model": {}})
    mngr.wait_until_finished()

    mesh_b = parallel.make_mesh(parallel.MeshConfig(data=2, expert=4))
    like = train.init_state(model, tx, 1, mesh_b)  # other values, the new layout
    got, data_state, meta = checkpoint.restore(mngr, 4, like)
    assert data_state == {"pos": 3} and meta["step"] == 4
    for a, b, l in zip(
        jax.tree.leaves(state), jax.tree.leaves(got), jax.tree.leaves(like), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert b.sharding == l.sharding
    experts = got["params"]["backbone"]["blocks"][0]["moe"]["w_up"]
    assert experts.sharding.spec[0] == "expert"  # laid out for mesh b, not a

    wrong = train.init_state(
        str2.ModelConfig(image=32, proposals=16, d_model=32, heads=4, kv_heads=2), tx, 0, mesh_b
    )
    with pytest.raises(checkpoint.CheckpointMismatch, match="shape"):
        checkpoint.restore(mngr, 4, wrong)
    mngr.close()


def test_gradient_accumulation_matches_one_batch():
    model = _tiny_model()
    opt = cfg.base().optimizer
    tx = optim.make(opt, 10)
    lr = optim.schedule(opt, 10)
    mesh = parallel.make_mesh(parallel.MeshConfig(data=2), devices=jax.devices()[:2])
    batch = str2.example_batch(model, 8)
    sh = parallel.batch_sharding(mesh)
    batch = jax.tree.map(lambda x: jax.device_put(x, sh), batch)
    out = {}
    for k in (1, 4):
        state = train.init_state(model, tx, 0, mesh)
        step = train.make_train_step(model, tx, lr, mesh, accumulation=k)
        out[k] = step(state, batch, None)
    for a, b in zip(
        jax.tree.leaves(out[1][0]["params"]), jax.tree.leaves(out[4][0]["params"]), strict=True
    ):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-4, atol=2e-6)
    np.testing.assert_allclose(out[1][1]["total"], out[4][1]["total"], rtol=1e-4)


@pytest.mark.parametrize("shape", ["linear", "1-sqrt"])
def test_wsd_schedule_by_hand(shape):
    opt = ml_collections.ConfigDict(cfg.base().optimizer.to_dict())
    opt.schedule, opt.cooldown_shape, opt.lr, opt.end_lr_ratio = "wsd", shape, 2.0, 0.0
    opt.warmup_steps, opt.cooldown_fraction = 2, 0.2
    s = optim.schedule(opt, 20)  # warm-up 0..2, stable 2..16, cooldown 16..20
    assert [float(s(t)) for t in (0, 1, 2, 10, 16)] == pytest.approx([0.0, 1.0, 2.0, 2.0, 2.0])
    down = {
        "linear": [1.5, 1.0, 0.5, 0.0],
        "1-sqrt": [2 * (1 - np.sqrt(k / 4)) for k in (1, 2, 3, 4)],
    }
    assert [float(s(t)) for t in (17, 18, 19, 20)] == pytest.approx(down[shape], abs=1e-6)
    # the stable phase does not depend on the run's length: a 40-step run has the same lr to 32
    longer = optim.schedule(opt, 40)
    assert [float(longer(t)) for t in range(17)] == [float(s(t)) for t in range(17)]
    assert float(longer(31)) == 2.0 and float(longer(36)) == pytest.approx(
        1.0 if shape == "linear" else 2 * (1 - np.sqrt(0.5))
    )


def test_schedule_warmup_and_restarts():
    opt = ml_collections.ConfigDict(cfg.base().optimizer.to_dict())
    opt.lr, opt.warmup_steps, opt.restart_period, opt.end_lr_ratio = 1.0, 10, 20, 0.1
    s = optim.schedule(opt, 70)
    assert float(s(0)) == 0.0 and float(s(5)) == pytest.approx(0.5)
    assert float(s(10)) == pytest.approx(1.0)
    assert float(s(20)) == pytest.approx(0.1 + 0.9 * 0.5, abs=1e-6)  # half-way down the first cycle
    assert float(s(29)) < 0.11 and float(s(30)) == pytest.approx(1.0)  # hard restart
    assert float(s(50)) == pytest.approx(1.0)
    # decay applies to matrices only
    tx = optim.make(opt, 70)
    params = {"kernel": jnp.ones((2, 2)), "bias": jnp.ones(2)}
    state = tx.init(params)
    zero = jax.tree.map(jnp.zeros_like, params)
    upd, _ = tx.update(zero, state, params)
    upd = jax.tree.map(np.asarray, upd)
    assert np.all(upd["bias"] == 0) and np.all(upd["kernel"] == 0)  # lr(0) = 0
    _, state = tx.update(zero, state, params)
    upd, _ = tx.update(zero, state, params)
    assert np.all(np.asarray(upd["bias"]) == 0) and np.all(np.asarray(upd["kernel"]) < 0)
    assert isinstance(tx, optax.GradientTransformation)


def test_a_damaged_latest_checkpoint_is_named_and_an_older_one_resumes(
    cache, tmp_path, capsys, monkeypatch
):
    """Then a save that fails (a full disk) ends the run with exit 1 and names the last complete
    checkpoint (bench/fault_bench.py --disk-full does it on a real full tmpfs)."""
    import errno

    import ml_collections as mlc

    def config(**kw) -> mlc.ConfigDict:
        from ml_collections import config_flags

        c = config_flags.config_flags._LoadConfigModule("tiny", TINY).get_config()
        c.unlock() if hasattr(c, "unlock") else None
        for k, v in {
            "data.cache_dir": cache,
            "data.synthetic_scenarios": 24,
            "steps": 4,
            "checkpoint.every": 2,
            "checkpoint.async_save": False,
            "eval.every": -1,
            "log.progress": False,
            **SAME_PROGRAM,
            **kw,
        }.items():
            section, _, key = k.rpartition(".")
            (c[section] if section else c)[key] = v
        return c

    workdir = tmp_path / "damaged"
    assert train.train(config(), workdir) == 0
    # damage every array file of step 4's parameters
    for f in (workdir / "checkpoints" / "4" / "params").rglob("*"):
        if f.is_file() and f.stat().st_size > 64 and "metadata" not in f.name:
            f.write_bytes(b"\0" * 16)
    with pytest.raises(cfg.ConfigError, match=r"/4: cannot be read .*restore_step=2"):
        train.train(config(steps=6), workdir)
    # a kill during an async save leaves the next step's temporary folder behind; orbax, removing
    # it while the resumed run saves that step again, can fail the save (seen by
    # bench/fault_bench.py's sweep kills): the resume removes such folders before anything starts
    stale = workdir / "checkpoints" / "3.orbax-checkpoint-tmp" / "params.orbax-checkpoint-tmp"
    stale.mkdir(parents=True)
    (stale / "junk").write_bytes(b"\0" * 100)
    capsys.readouterr()
    assert train.train(config(steps=6, **{"checkpoint.restore_step": 2}), workdir) == 0
    assert (
        "3.orbax-checkpoint-tmp (a save interrupted before it completed)" in capsys.readouterr().err
    )
    assert (workdir / "checkpoints" / "4.set-aside").is_dir()  # kept, not deleted
    assert checkpoint.steps_on_disk(workdir / "checkpoints")[-1] == 6
    assert not list((workdir / "checkpoints").glob("*.orbax-checkpoint-tmp*"))

    save = checkpoint.save

    def full_disk_at_8(mngr, step, *args):
        if step == 8:
            raise OSError(errno.ENOSPC, "No space left on device")
        return save(mngr, step, *args)

    monkeypatch.setattr(checkpoint, "save", full_disk_at_8)
    assert train.train(config(steps=10), workdir) == train.EXIT_SAVE_FAILED
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last == (
        f"error: writing to {workdir} failed (No space left on device); the last complete "
        f"checkpoint is {workdir / 'checkpoints' / '6'}; make room and rerun the same command "
        "to resume from it"
    )
    assert checkpoint.steps_on_disk(workdir / "checkpoints")[-1] == 6


def test_a_checkpoint_restores_across_the_block_layouts(tmp_path):
    """An unrolled run's checkpoint resumes a `scan_layers` run (blocks stacked over the layers):
    parameters and optimizer moments converted onto the scanned state's shardings, and back. The
    weight decay masks of the two layouts agree ([L, d] norm scales are not matrices)."""
    from str2_jax.model import layers

    model = dataclasses.replace(_tiny_model(), layers=2, vit_depth=2)
    scanned = dataclasses.replace(model, scan_layers=True)
    tx = optim.make(cfg.base().optimizer, 10)
    masks = optim.matrices(str2.init(model, jax.random.key(0)))
    stacked_masks = optim.matrices(str2.init(scanned, jax.random.key(0)))
    for part in ("backbone", "vit"):
        want_mask = jax.tree.leaves(masks[part]["blocks"][0])
        assert jax.tree.leaves(stacked_masks[part]["blocks"]) == want_mask

    mesh = parallel.make_mesh(parallel.MeshConfig(data=2, fsdp=4))
    state = train.init_state(model, tx, 0, mesh)
    leaves, tree = jax.tree.flatten(state)  # every leaf its own values, moments too
    state = jax.jit(
        lambda leaves: jax.tree.unflatten(
            tree, [x + i + 0.5 if x.dtype == jnp.float32 else x for i, x in enumerate(leaves)]
        ),
        out_shardings=jax.tree.map(lambda x: x.sharding, state),
    )(leaves)
    mngr = checkpoint.manager(tmp_path / "ck", async_save=False)
    checkpoint.save(mngr, 1, state, {"pos": 1}, {"model": {}})
    like = train.init_state(scanned, tx, 5, mesh)
    got, _, _ = checkpoint.restore(mngr, 1, like)
    w_up = got["params"]["backbone"]["blocks"]["moe"]["w_up"]  # [L, E, d, h]
    assert w_up.shape[0] == 2 and w_up.sharding.spec[:3] == (None, None, "fsdp")
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(like), strict=True):
        assert a.shape == b.shape and a.sharding == b.sharding
    unrolled = layers.blocks_layout(jax.tree.map(np.asarray, got), stacked=False)
    for a, b in zip(jax.tree.leaves(unrolled), jax.tree.leaves(state), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    params, _ = checkpoint.restore_params(mngr, 1, like["params"])
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(got["params"]), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

    checkpoint.save(mngr, 2, got, {"pos": 2}, {"model": {}})
    back, _, _ = checkpoint.restore(mngr, 2, train.init_state(model, tx, 5, mesh))
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(state), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    mngr.close()


def test_a_resume_may_change_how_the_model_runs_not_which_model(cache, tmp_path):
    """A workdir's run resumes under another `scan_layers` or `remat` (the same function, its
    checkpoint converted on restore); any other model field is refused before anything is trained."""
    from ml_collections import config_flags

    c = config_flags.config_flags._LoadConfigModule("tiny", TINY).get_config()
    c.data.cache_dir, c.data.synthetic_scenarios, c.eval.every = cache, 24, -1
    saved = tmp_path / "config.json"
    for field, before, ok in (
        ("scan_layers", True, True),
        ("remat", "dots", True),
        ("d_model", 48, False),
    ):
        saved.write_text(json.dumps({"model": {**c.model.to_dict(), field: before}}))
        if ok:
            train.setup(c, tmp_path).mngr.close()
        else:
            with pytest.raises(SystemExit, match=f"another model \\(model.{field} was {before}"):
                train.setup(c, tmp_path)


def test_a_checkpoint_with_the_older_unused_rng_still_restores(tmp_path):
    """Checkpoints written before the state dropped its never-used random key hold train =
    {"step", "rng"}: they restore, the key is dropped, everything else comes back as saved."""
    import grain

    from str2_jax.model import sizes

    model = sizes.get("ladder-00", patch=32)
    opt = cfg.base().optimizer
    tx = optim.make(opt, 10)
    mesh = parallel.make_mesh(parallel.MeshConfig(), devices=jax.devices()[:1])
    state = train.init_state(model, tx, 3, mesh)
    assert set(state) == {"params", "opt_state", "step"}
    mngr = checkpoint.manager(tmp_path / "ckpt", async_save=False)
    old_key = jax.random.key_data(jax.random.key(4))
    mngr.save(  # the older layout, as checkpoint.save wrote it
        7,
        args=checkpoint.ocp.args.Composite(
            params=checkpoint.ocp.args.StandardSave(state["params"]),
            opt_state=checkpoint.ocp.args.StandardSave(state["opt_state"]),
            train=checkpoint.ocp.args.StandardSave({"step": state["step"] + 7, "rng": old_key}),
            data=grain.checkpoint.CheckpointSave(checkpoint.IteratorState({"position": 3})),
            meta=checkpoint.ocp.args.JsonSave({"step": 7}),
        ),
    )
    mngr.wait_until_finished()
    like = train.init_state(model, tx, 0, mesh)
    got, data, meta = checkpoint.restore(mngr, 7, like)
    assert set(got) == {"params", "opt_state", "step"} and int(got["step"]) == 7
    assert data == {"position": 3} and meta["step"] == 7
    for a, b in zip(jax.tree.leaves(got["params"]), jax.tree.leaves(state["params"]), strict=True):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    mngr.close()
