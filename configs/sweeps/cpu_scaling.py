"""The CPU scaling sweep of issue 14 (results/cpu_scaling/): L(N) on fresh data and L(D) on nested
scenario subsets, in the cpu_scaling family (32 px patches, 285 tokens; cpu_scaling_lr.py),
every width at the lr of the calibrated rule.

    bash results/cpu_scaling/run.sh        # calibration, rule, sweep, fits: resumable

L(N): 6 sizes, ladder-00 .. ladder-3 (17k to 2.9M non-embedding parameters, 2.2 decades), each
trained on BUDGET samples of the whole 31k-window training split (D = 0: 0.76 epochs, so every
sample is fresh), with cooldown branches at 1/4 and 1/2 of the budget: the annealed losses
at 3 budgets give the doubling test and IsoFLOP profiles.
L(D): ladder-0 on the windows of 6 nested scenario subsets (30 .. 960 scenarios, 1.5 decades),
BUDGET samples each (many epochs of the small subsets), 8 evaluations, and cooldown branches at 1/4
and 1/2 of the budget: Kaplan's early stopping over the annealed losses at the 3 budgets (under WSD
the validation curve ends in the cooldown, so its own minimum is biased to the last evaluation;
convergence.annealed_early_stop). The points in results/cpu_scaling/results_L_D.jsonl predate the
branches (folder sweeps/cpu_scaling_d, commit 298b64b).
The smallest size has 3 seeds: the seed noise the fits' parametric bootstrap uses.
L_D_long: the two smallest L(D) subsets (30 and 60 scenarios) at twice the budget, with branches at
1/8, 1/4 and 1/2 (the same 6k, 12k and 24k samples as L_D's, and 48k): whether these points reach
their early-stopping minimum at all on this machine (none of L_D's does by 24k samples).
L_D_larger: the smallest L(D) subset (30 scenarios) with ladder-2 (0.87M non-embedding parameters,
13x ladder-0's), L_D's budget and branches: whether a larger model overfits where ladder-0 does not.
bridge: the three smallest L(N) sizes again on the full input (16 px patches, 873 tokens), same
budget, lr rule and branches: the issue's check that the 32 px family ranks the sizes as the full
input does, with overlapping exponent intervals.
"""

import importlib.util
import json
from pathlib import Path

from str2_jax.scaling.sweep import base

_spec = importlib.util.spec_from_file_location(
    "cpu_scaling_lr", Path(__file__).with_name("cpu_scaling_lr.py")
)
_calibration = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_calibration)
family = _calibration.family  # the family's settings, shared with the calibration

RULE = Path("results/cpu_scaling/lr_rule.json")  # written by the calibration (run.sh)
# samples per point: 3000 steps of 8. The calibration's ladder-0 and ladder-2 runs drop below 20 %
# of their plateau at steps 290-320 (results/cpu_scaling/README.md), and the past-the-drop flag asks
# for 8x that; 24k samples are 0.76 epochs of the 31k training windows, so L(N) still sees fresh data
BUDGET = 24_000
L_N_SIZES = ("ladder-00", "ladder-01", "ladder-0", "ladder-1", "ladder-2", "ladder-3")
L_D_SIZE, L_D_SCENARIOS = "ladder-0", (30, 60, 120, 240, 480, 960)
BRIDGE_SIZES = L_N_SIZES[:3]


def lr_rule() -> tuple[float, float]:
    if not RULE.exists():
        raise SystemExit(
            f"error: {RULE}: no lr rule yet; run the calibration first "
            "(configs/sweeps/cpu_scaling_lr.py, then python -m str2_jax.scaling.lr_rule)"
        )
    rule = json.loads(RULE.read_text())
    return (rule["a"], rule["b"])


def get_config(arg: str = "L_N"):
    """arg: "L_N", "L_D", "L_D_long", "L_D_larger" or "bridge" (a folder each: their points differ in D's unit,
    budget or input)."""
    c = family(base())
    c.lr_rule = lr_rule()
    c.budget_samples = BUDGET
    if arg == "L_N":
        c.directory = "sweeps/cpu_scaling_n"
        # the longest runs first: on 2 slots the sweep's wall time is then close to half its
        # CPU time, and a session that must stop leaves the short points (cheap to resume) undone
        c.points = tuple((size, 0) for size in reversed(L_N_SIZES))
        c.extra_seeds = ((L_N_SIZES[0], (1, 2)),)
        c.branches = (0.25, 0.5)
        c.eval_points = 1
    elif arg == "L_D":
        c.directory = "sweeps/cpu_scaling_d_annealed"
        c.d_unit = "scenarios"
        c.points = tuple((L_D_SIZE, d) for d in L_D_SCENARIOS)
        c.branches = (0.25, 0.5)
        c.eval_points = 8
    elif arg == "L_D_long":
        c.directory = "sweeps/cpu_scaling_d_long"
        c.d_unit = "scenarios"
        c.budget_samples = 2 * BUDGET
        c.points = tuple((L_D_SIZE, d) for d in L_D_SCENARIOS[:2])
        c.branches = (0.125, 0.25, 0.5)
        c.eval_points = 8
    elif arg == "L_D_larger":
        c.directory = "sweeps/cpu_scaling_d_larger"
        c.d_unit = "scenarios"
        c.points = (("ladder-2", L_D_SCENARIOS[0]),)
        c.branches = (0.25, 0.5)
        c.eval_points = 8
    elif arg == "bridge":
        c.directory = "sweeps/cpu_scaling_bridge"
        c.overrides.model__patch = 16  # the full input: 4 x (196 + 1) + 5 + 80 = 873 tokens
        c.points = tuple((size, 0) for size in reversed(BRIDGE_SIZES))
        c.branches = (0.25, 0.5)
        c.eval_points = 1
    else:
        raise SystemExit(
            f"error: cpu_scaling: 'L_N', 'L_D', 'L_D_long', 'L_D_larger' or 'bridge', not {arg!r}"
        )
    return c
