"""Open-loop metrics against values computed by hand on crafted trajectories."""

import numpy as np
import pytest

from str2_jax import metrics

T = np.arange(1, 81) * 0.1  # s


def straight(n=1, speed=5.0):
    """n identical targets driving straight along x at `speed` m/s, yaw 0."""
    tr = np.zeros((n, 80, 3))
    tr[..., 0] = speed * T
    return tr


def test_constant_offset():
    target = straight(2)
    pred = target.copy()
    pred[..., 1] += 2.0  # 2 m lateral everywhere
    pred[..., 2] += 0.1  # 0.1 rad everywhere
    m = metrics.displacement_metrics(pred, target)
    for h in (1, 3, 5, 8):
        assert m[f"ade_{h}s"] == pytest.approx(2.0)
        assert m[f"fde_{h}s"] == pytest.approx(2.0)
        assert m[f"ahe_{h}s"] == pytest.approx(0.1)
        assert m[f"fhe_{h}s"] == pytest.approx(0.1)
    assert m["miss_rate"] == 0.0
    score, per = metrics.ols(pred, target, None, [7, 7])
    # (ADE 1 - 2/8, FDE 1 - 2/8, 2 x AHE 1 - 0.1/0.8, 2 x FHE) / 6
    assert score == pytest.approx((0.75 + 0.75 + 2 * 0.875 + 2 * 0.875) / 6)
    assert list(per) == [7]


def test_growing_error_horizons_and_ols_rates():
    target = straight(1)
    pred = target.copy()
    pred[..., 1] += 1.0 * T  # 1 m of error per second
    m = metrics.displacement_metrics(pred, target)
    assert m["ade_1s"] == pytest.approx(0.55)  # mean of 0.1 ... 1.0
    assert m["fde_1s"] == pytest.approx(1.0)
    assert m["ade_8s"] == pytest.approx(4.05)  # mean of 0.1 ... 8.0
    assert m["fde_8s"] == pytest.approx(8.0)
    assert m["fde_3s"] == pytest.approx(3.0)
    # 1 Hz: points at 1, 2, ..., h s -> ADE_h = (h + 1) / 2, FDE_h = h
    ade_1hz = np.mean([2.0, 3.0, 4.5])
    fde = np.mean([3.0, 5.0, 8.0])
    want_1hz = ((1 - ade_1hz / 8) + (1 - fde / 8) + 4.0) / 6
    assert metrics.ols(pred, target, None, [0], "1hz")[0] == pytest.approx(want_1hz)
    # 10 Hz: every point -> ADE_h = (10 h + 1) / 20
    ade_10hz = np.mean([(10 * h + 1) / 20 for h in (3, 5, 8)])
    want_10hz = ((1 - ade_10hz / 8) + (1 - fde / 8) + 4.0) / 6
    assert metrics.ols(pred, target, None, [0], "10hz")[0] == pytest.approx(want_10hz)
    with pytest.raises(ValueError, match="rate"):
        metrics.ols(pred, target, None, [0], "2hz")


def test_miss_thresholds_are_strict_per_horizon():
    target = straight(1)
    pred = target.copy()
    # 6.0 m at 3 s (not above 6), 10 m at 5 s (above 8), 16 m at 8 s (not above 16)
    pred[..., 1] += 2.0 * T
    m = metrics.displacement_metrics(pred, target)
    assert m["miss_rate_3s"] == 0.0
    assert m["miss_rate_5s"] == 1.0
    assert m["miss_rate_8s"] == 0.0
    assert m["miss_rate"] == 1.0


def test_ols_miss_gate_per_scenario():
    target = straight(7)
    pred = target.copy()
    pred[3, :, 1] += 20.0  # window 3 misses at every horizon
    pred[6, :, 1] += 20.0  # window 6 too
    scenario = np.array([1, 1, 1, 1, 2, 2, 2])  # scenario 1: 1 miss in 4 (0.25), scenario 2: 1 in 3
    score, per = metrics.ols(pred, target, None, scenario)
    # scenario 1: mean ADE = FDE = 20 / 4 = 5 m -> 1 - 5/8; headings exact
    s1 = (2 * (1 - 5 / 8) + 4.0) / 6
    assert per[1] == pytest.approx(s1)
    assert per[2] == 0.0  # miss ratio 1/3 is above 0.3
    assert score == pytest.approx(s1 / 2)


def test_ols_miss_ratio_of_exactly_0_3_passes_as_in_nuplan():
    """3 misses in 10 windows: nuplan-devkit keeps the scenario (np.all(miss_rates <= 0.3)).
    Mean ADE = FDE = 3 x 20 / 10 = 6 m -> sub-scores 1 - 6/8 = 0.25; headings exact."""
    target = straight(10)
    pred = target.copy()
    pred[:3, :, 1] += 20.0
    score, _ = metrics.ols(pred, target, None, np.zeros(10))
    assert score == pytest.approx((0.25 + 0.25 + 4.0) / 6)  # 0.75, not 0
    pred[3, :, 1] += 20.0  # 4 in 10: above 0.3
    assert metrics.ols(pred, target, None, np.zeros(10))[0] == 0.0


def test_ols_10hz_gate_counts_missed_windows_as_the_original_code():
    """The original code zeroes a scenario from 5 missed windows on, whatever the ratio."""
    target = straight(20)
    pred = target.copy()
    pred[:4, :, 1] += 20.0  # 4 of 20 miss (ratio 0.2): kept
    err = 4 * 20.0 / 20  # mean ADE = FDE = 4 m
    want = (2 * (1 - err / 8) + 4.0) / 6
    assert metrics.ols(pred, target, None, np.zeros(20), "10hz")[0] == pytest.approx(want)
    pred[4, :, 1] += 20.0  # 5 of 20 (ratio 0.25, which nuPlan keeps): zeroed
    assert metrics.ols(pred, target, None, np.zeros(20), "10hz")[0] == 0.0
    assert metrics.ols(pred, target, None, np.zeros(20), "1hz")[0] > 0.0


def test_invalid_steps_are_left_out():
    target = straight(2)
    pred = target.copy()
    pred[0, :, 1] += 1.0
    pred[1, :, 1] += 3.0
    valid = np.ones((2, 80), bool)
    valid[1, 40:] = False  # sample 1 is logged for 4 s only
    m = metrics.displacement_metrics(pred, target, valid)
    assert m["ade_1s"] == pytest.approx(2.0)  # both samples
    assert m["fde_8s"] == pytest.approx(1.0)  # sample 0 only
    assert m["ade_8s"] == pytest.approx(2.0)  # each sample's mean over its own valid steps


def test_nan_at_masked_steps_drops_only_those_steps():
    """A NaN in a masked step (the target or the prediction) is left out of that step only: the
    window still counts in ADE / AHE / miss rates / OLS with its valid steps."""
    target = straight(2)
    pred = target.copy()
    pred[:, :, 1] += 1.0
    valid = np.ones((2, 80), bool)
    valid[1, 70:] = False
    target[1, 70:] = np.nan
    pred[1, 75:] = np.nan
    m = metrics.displacement_metrics(pred, target, valid)
    assert m["ade_8s"] == pytest.approx(1.0) and m["ahe_8s"] == pytest.approx(0.0)
    assert m["fde_8s"] == pytest.approx(1.0)  # sample 0's final step only
    assert m["miss_rate"] == 0.0
    score, _ = metrics.ols(pred, target, valid, [0, 0])
    assert score == pytest.approx((2 * (1 - 1 / 8) + 4.0) / 6)


def test_wrapped_yaw_error():
    target = straight(1)
    target[..., 2] = np.pi - 0.05
    pred = target.copy()
    pred[..., 2] = -np.pi + 0.05  # 0.1 rad apart across the wrap
    assert metrics.displacement_metrics(pred, target)["ahe_8s"] == pytest.approx(0.1)


def test_baselines():
    ego_past = np.zeros((1, 4, 7))
    ego_past[0, -1, 4] = 5.0  # 5 m/s at t0, heading 0
    cv = metrics.constant_velocity(ego_past)
    np.testing.assert_allclose(cv[0, -1], [40.0, 0.0, 0.0])
    target = straight(1, speed=5.0)
    target[0, :, 1] = 0.5 * T  # drifting left at 0.5 m/s
    r = metrics.with_baselines(cv, target, None, [0], ego_past)
    assert r["log_replay"]["ade_8s"] == 0.0 and r["log_replay"]["ols"] == 1.0
    assert r["constant_velocity"]["fde_8s"] == pytest.approx(4.0)
    assert r["model"]["ade_8s"] == r["constant_velocity"]["ade_8s"]


def test_shape_errors_are_named():
    with pytest.raises(ValueError, match=r"\[N, T, 3\]"):
        metrics.displacement_metrics(np.zeros((2, 80, 2)), np.zeros((2, 80, 2)))
