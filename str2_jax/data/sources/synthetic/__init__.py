"""A procedural driving world: the embedded default data source and the source for large sweeps.

Each scenario is a junction with K arms of straight multi-lane road (right-hand traffic):
K = 2 gives a straight road or a curve (a long smooth connector region between two arms at an
angle), K = 3 a T junction, K = 4 a four-way junction. Junctions are signalised (cycling
green / yellow / all-red phases per arm group) or all-way-stop. Arms carry lanes with boundaries,
roadblocks, stop lines, crosswalks and walkways; sometimes a car park.

Road users:
- vehicles (the ego among them) and cyclists follow lanes with the Intelligent Driver Model (IDM):
  they follow their leader, stop for red (and for yellow when they can), stop at all-way stops and
  go in arrival order, wait while a conflicting vehicle is inside the junction, turn left only
  through gaps in oncoming traffic, yield to pedestrians on crosswalks, and change lanes: when
  their lane does not allow their turn (mandatory) or to pass a slow leader (discretionary), each
  after a gap check, blended laterally over a distance (`lane_change_s` at the starting speed);
  everyone slows for bends to a comfortable lateral acceleration;
- more vehicles enter at the far ends of the inbound lanes during the scenario;
- pedestrians cross at crosswalks (at signals, while the crossed arm has red) or walk along
  walkways; parked cars, cones, barriers and construction zones stand at the kerb.
The ego is driven by the same expert along its route: a random turn at the junction.

Everything depends only on the seed: scenarios are simulated in batches for speed (one set of flat
arrays, lane ids unique across the batch so scenarios never interact), and a scenario comes out
identical whether it is generated alone or in any batch.

The package, one job per module: `config` (knobs, seeds), `layout` (the road), `actors` (the road
users at the start), `simulate` (the batched traffic, phase by phase), `export` (a Scenario),
`report` (the behaviour report and its CLI).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np

from str2_jax.data.scenario import Scenario
from str2_jax.data.sources.synthetic.actors import spawn
from str2_jax.data.sources.synthetic.config import (
    CONNECTOR,
    INBOUND,
    OUTBOUND,
    SyntheticConfig,
    scenario_seed,
)
from str2_jax.data.sources.synthetic.export import to_scenario
from str2_jax.data.sources.synthetic.layout import Layout, build_layout
from str2_jax.data.sources.synthetic.report import behaviour_report, kinematics, main
from str2_jax.data.sources.synthetic.simulate import simulate as simulate_traffic

__all__ = [
    "CONNECTOR",
    "INBOUND",
    "OUTBOUND",
    "SyntheticConfig",
    "behaviour_report",
    "generate",
    "generate_batch",
    "iterate",
    "kinematics",
    "main",
    "scenario_seed",
    "simulate_batch",
]


def generate(seed: int, config: SyntheticConfig = SyntheticConfig()) -> Scenario:
    """One scenario from a seed."""
    return generate_batch([seed], config)[0]


def generate_batch(
    seeds: Sequence[int],
    config: SyntheticConfig = SyntheticConfig(),
    ids: Sequence[str] | None = None,
) -> list[Scenario]:
    """Scenarios for `seeds`, simulated together; each depends only on its own seed."""
    return simulate_batch(seeds, config, ids)[0]


def iterate(
    num: int, base_seed: int, config: SyntheticConfig = SyntheticConfig(), batch: int = 64
) -> Iterator[Scenario]:
    """Scenarios 0..num-1 of the dataset `base_seed`, generated `batch` at a time."""
    for start in range(0, num, batch):
        seeds = [scenario_seed(base_seed, k) for k in range(start, min(num, start + batch))]
        yield from generate_batch(
            seeds,
            config,
            ids=[f"synthetic-{base_seed}-{k}" for k in range(start, start + len(seeds))],
        )


def simulate_batch(
    seeds: Sequence[int], cfg: SyntheticConfig, ids: Sequence[str] | None = None
) -> tuple[list[Scenario], list[np.ndarray], list[Layout]]:
    """(scenarios, the ego's lane per step [T] (local ids), layouts) of a batch of seeds."""
    layouts, actors = [], []
    for seed in seeds:
        rng = np.random.default_rng(np.random.SeedSequence(int(seed) % 2**63))
        lay = build_layout(rng, cfg)
        actors.append(spawn(rng, lay, cfg))
        layouts.append(lay)
    sim = simulate_traffic(layouts, actors, cfg)
    ids = list(ids) if ids is not None else [f"synthetic-seed-{s}" for s in seeds]
    scenarios = [
        to_scenario(layouts[b], actors[b], sim, b, cfg, ids[b]).validate()
        for b in range(len(seeds))
    ]
    ego_lanes = [sim.lane[sim.agent_slice[b].start] - sim.lane_offset[b] for b in range(len(seeds))]
    return scenarios, ego_lanes, layouts
