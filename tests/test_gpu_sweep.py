"""The one-GPU sweep (configs/sweeps/gpu15.py, str2_jax/scaling/gpu_sweep.py): its vmapped step
equals each member trained alone, and its dry run writes every output on a CPU."""

import json

import jax
import jax.numpy as jnp
import numpy as np

from str2_jax import cli
from str2_jax import config as cfg
from str2_jax.model import sizes, str2
from str2_jax.scaling import gpu_sweep

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


def test_the_vmapped_step_equals_each_member_alone():
    """Two members (seeds 0 and 1, lrs 1e-3 and 4e-3) in one vmapped step == each on its own, to
    float32 reassociation: all but 0.1 % of the parameters to 1e-7, the rest (Adam's normalised
    update of a near-zero gradient amplifies its rounding) within 1e-5, a quarter of a percent of
    one step at lr 4e-3."""
    model = sizes.get("ladder-00", patch=32)
    opt = cfg.base().optimizer
    opt.cooldown_fraction, opt.end_lr_ratio = 0.2, 0.0
    step, init = gpu_sweep.make_step(model, opt)
    batches = [str2.example_batch(model, 4, seed=i) for i in range(3)]

    def train(seeds, lrs):
        params, state = init(jnp.array(seeds))
        for b in batches:
            params, state, _ = step(params, state, jnp.array(lrs), 6, 1, b)
        return params

    both = train([0, 1], [1e-3, 4e-3])
    for j, (seed, lr) in enumerate([(0, 1e-3), (1, 4e-3)]):
        alone = train([seed], [lr])
        a = np.concatenate([np.ravel(x[j]) for x in jax.tree.leaves(both)])
        b = np.concatenate([np.ravel(x[0]) for x in jax.tree.leaves(alone)])
        close = np.abs(a - b) <= 1e-7 + 2e-5 * np.abs(b)
        assert close.mean() >= 0.999 and np.abs(a - b).max() <= 1e-5


def test_wsd_fraction_is_optim_wsd():
    import ml_collections

    from str2_jax import optim

    opt = ml_collections.ConfigDict(
        {"lr": 1.0, "warmup_steps": 5, "cooldown_fraction": 0.2, "end_lr_ratio": 0.0,
         "cooldown_shape": "linear"}
    )  # fmt: skip
    ref = optim.wsd(opt, 40)
    got = [float(gpu_sweep.wsd_fraction(c, 40, 5, 0.2, 0.0)) for c in range(41)]
    np.testing.assert_allclose(got, [float(ref(c)) for c in range(41)], atol=1e-6)


def test_the_dry_run_writes_every_output(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(ROOT)
    out = tmp_path / "g"
    args = ["--config", "configs/sweeps/gpu15.py", "--out", str(out), "--dry-run"]
    # the device session's flags: the cache outside the results, the budget given
    code = gpu_sweep.main([*args, "--cache", str(tmp_path / "c"), "--budget-s", "60"])
    assert code == 0
    assert (tmp_path / "c" / "manifest.json").exists() and not (out / "cache").exists()
    rows = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    # ladder-00 as a vmap of 2 lrs, ladder-01 alone; 3 budgets each (8 steps, branches at 2, 4)
    assert len(rows) == 9 and sorted({r["steps"] for r in rows}) == [2, 4, 8]
    config = gpu_sweep.load_config("configs/sweeps/gpu15.py", dry_run=True)
    lr = gpu_sweep.rule_lr(config, "ladder-00")  # the calibrated rule's, or 2e-3 without one
    assert {r["run_id"] for r in rows if r["size"] == "ladder-00" and r["steps"] == 8} == {
        f"ladder-00_s0_lr{lr * f:.3g}" for f in (1.0, 2.0)
    }
    for r in rows:
        assert r["val_loss"] > 0 and r["val_loss_se"] > 0 and "past_drop" in r["flags"]
        assert (r["parent"] == "") == (r["steps"] == 8)
    timing = json.loads((out / "timing.json").read_text())
    assert set(timing["sizes"]) == {"ladder-00", "ladder-01"} and timing["compute_flops"] > 0
    assert json.loads((out / "fit_L_N.json").read_text())["n_points"] == 3
    assert len(json.loads((out / "isoflop.json").read_text())["profiles"]) >= 1
    # the full sweep given the dry run's cache refuses it before anything runs
    full = ["--config", "configs/sweeps/gpu15.py", "--out", str(tmp_path / "full")]
    assert gpu_sweep.main([*full, "--cache", str(tmp_path / "c")]) == cli.EXIT_BAD_INPUT
    assert "a cache of other settings" in capsys.readouterr().err
