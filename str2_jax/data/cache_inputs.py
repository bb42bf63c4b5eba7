"""What a cache build reads: the inputs of each source, listed in a fixed order, and read in ranges.

A build lists its inputs once (`list_inputs`), assigns contiguous ranges of them to shards, and
reads each range wherever the shard is built: in this process, in a worker process, in a Slurm
task or in a Beam worker. `Inputs` is therefore a small picklable value: the settings and the input
names, nothing opened.

One input is one scenario for the synthetic world (an index), Argoverse 2 (a scenario or log
folder) and ScenarioNet (a pickle); for nuPlan it is one log `.db`, which holds many scenarios.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from str2_jax.data.scenario import Scenario, ScenarioError

SOURCES = ("synthetic", "av2", "scenarionet", "nuplan")
SYNTHETIC_BATCH = 64  # scenarios simulated together (each depends only on its own seed)


@dataclasses.dataclass(frozen=True)
class Inputs:
    """The ordered inputs of a build. `names[i]` is the i-th input (an id or a path)."""

    source: str
    names: tuple[str, ...]
    options: tuple[tuple[str, Any], ...] = ()  # source options (nuPlan: maps, filter), sorted

    def __len__(self) -> int:
        return len(self.names)

    @property
    def one_scenario_each(self) -> bool:
        """True when every input is one scenario (a progress total is then known)."""
        return self.source != "nuplan"

    def read(self, start: int, stop: int) -> Iterator[tuple[str, Scenario | ScenarioError]]:
        """(name, Scenario or the error that refused it) for the inputs start..stop-1, in order."""
        names = self.names[start:stop]
        if self.source == "synthetic":
            from str2_jax.data.sources import synthetic

            seed = dict(self.options)["seed"]
            for b in range(0, len(names), SYNTHETIC_BATCH):
                ids = names[b : b + SYNTHETIC_BATCH]
                seeds = [synthetic.scenario_seed(seed, start + b + k) for k in range(len(ids))]
                yield from zip(ids, synthetic.generate_batch(seeds, ids=ids), strict=True)
            return
        if self.source == "nuplan":
            from str2_jax.data.sources import nuplan

            opts = dict(self.options)
            for name in names:
                yield from nuplan.read_log(name, opts["maps"], opts["scenario_filter"])
            return
        module = _file_module(self.source)
        for name in names:
            try:
                yield name, module.read(name)
            except ScenarioError as e:
                yield name, e


def list_inputs(source: str, *, input: str | None = None, **options: Any) -> Inputs:
    """The inputs of a source, in their fixed order. Raises SystemExit("error: ...") when there
    are none or the arguments do not fit the source."""
    if source == "synthetic":
        n = int(options.get("num_scenarios") or 0)
        if n <= 0:
            raise SystemExit("error: --source synthetic needs --num-scenarios > 0")
        seed = int(options["seed"])
        names = tuple(f"synthetic-{seed}-{k}" for k in range(n))
        return Inputs(source, names, (("seed", seed),))
    if source not in SOURCES:
        raise SystemExit(f"error: unknown source {source!r} (one of {', '.join(SOURCES)})")
    if input is None or not Path(input).is_dir():
        raise SystemExit(f"error: --source {source} needs --input DIR (got {input})")
    if source == "nuplan":
        from str2_jax.data.sources import nuplan

        maps = options.get("maps")
        if maps is None or not Path(maps).is_dir():
            raise SystemExit(f"error: --source nuplan needs --maps DIR (got {maps})")
        paths = nuplan.find_inputs(input)
        extra = (("maps", str(maps)), ("scenario_filter", options.get("scenario_filter")))
    else:
        paths = _file_module(source).find_inputs(input)
        extra = ()
    if not paths:
        raise SystemExit(f"error: no {source} inputs under {input}")
    return Inputs(source, tuple(str(p) for p in paths), extra)


def _file_module(source: str):
    if source == "av2":
        from str2_jax.data.sources import av2

        return av2
    from str2_jax.data.sources import scenarionet

    return scenarionet
