"""The README's closed-loop table from the reports in this folder (missing runs print as -; a score
from an older version of the metrics, `sim/metrics.py`'s VERSION, with a dagger; one planned with an
older version of the planner's code, `simulate.planner_version`: the `idm` planner's, PDM-Closed's and
STR2's, with a double dagger).

.venv/bin/python results/closed_loop/table.py
"""

from __future__ import annotations

import json
from pathlib import Path

from str2_jax.sim.metrics import VERSION
from str2_jax.simulate import planner_version

HERE = Path(__file__).parent
ROWS = [
    ("synthetic val (22), world 1", "synthetic", "log_replay", "NR-CLS"),
    ("synthetic val (22), world 2", "synthw2", "log_replay", "NR-CLS"),
    ("synthetic all (200), world 2", "synthw2all", "log_replay", "NR-CLS"),
    ("Argoverse 2 fixtures (2)", "av2", "log_replay", "NR-CLS"),
    ("nuScenes fixtures (2)", "nuscenes", "log_replay", "NR-CLS"),
    ("synthetic val (22), world 2", "synthw2", "idm", "R-CLS"),
    ("Argoverse 2 fixtures (2)", "av2", "idm", "R-CLS"),
    ("nuScenes fixtures (2)", "nuscenes", "idm", "R-CLS"),
]
PLANNERS = ("log_replay", "constant_velocity", "idm", "pdm_closed", "str2_raw", "str2")


def cls(name: str, agents: str, planner: str) -> tuple[float, str] | None:
    """The planner's CLS on a row and its marks (empty if made with today's metrics and planner): its
    own report first, else a baseline in another planner's report (today's first)."""
    found, today = [], planner_version(planner)
    for path in sorted(HERE.glob(f"{name}-{agents}-*.json")):
        report = json.loads(path.read_text())
        own = report["planner"] == planner
        run = report if own else report["baselines"].get(planner)
        if run is None:
            continue
        marks = "" if report.get("metrics_version", 1) == VERSION else "†"
        if today is not None and run.get("planner_version", 1) < today:
            marks += "‡"
        found.append((len(marks), 0 if own else 1, run["cls"], marks))
    if not found:
        return None
    _, _, value, marks = min(found)
    return value, marks


def main() -> None:
    print("| scenarios | score | " + " | ".join(PLANNERS) + " |")
    print("| --- | --- |" + " ---: |" * len(PLANNERS))
    for label, name, agents, score in ROWS:
        cells = [cls(name, agents, p) for p in PLANNERS]
        text = ["-" if c is None else f"{c[0]:.3f}" + (f" {c[1]}" if c[1] else "") for c in cells]
        print(f"| {label} | {score} | " + " | ".join(text) + " |")


if __name__ == "__main__":
    main()
