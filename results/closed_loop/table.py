"""The README's closed-loop table from the reports in this folder (missing runs print as -; a score
from an older version of the metrics, `sim/metrics.py`'s VERSION, with a dagger).

.venv/bin/python results/closed_loop/table.py
"""

from __future__ import annotations

import json
from pathlib import Path

from str2_jax.sim.metrics import VERSION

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


def cls(name: str, agents: str, planner: str) -> tuple[float, bool] | None:
    """The planner's CLS on a row and whether the metrics were today's: its own report first, else
    a baseline in another planner's report (today's metrics first)."""
    found = []
    for path in sorted(HERE.glob(f"{name}-{agents}-*.json")):
        report = json.loads(path.read_text())
        current = report.get("metrics_version", 1) == VERSION
        if report["planner"] == planner:
            found.append((not current, 0, report["cls"]))
        elif planner in report["baselines"]:
            found.append((not current, 1, report["baselines"][planner]["cls"]))
    if not found:
        return None
    stale, _, value = min(found)
    return value, not stale


def main() -> None:
    print("| scenarios | score | " + " | ".join(PLANNERS) + " |")
    print("| --- | --- |" + " ---: |" * len(PLANNERS))
    for label, name, agents, score in ROWS:
        cells = [cls(name, agents, p) for p in PLANNERS]
        text = ["-" if c is None else f"{c[0]:.3f}" + ("" if c[1] else " †") for c in cells]
        print(f"| {label} | {score} | " + " | ".join(text) + " |")


if __name__ == "__main__":
    main()
