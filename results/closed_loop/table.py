"""The README's closed-loop table from the reports in this folder (missing runs print as -).

.venv/bin/python results/closed_loop/table.py
"""

from __future__ import annotations

import json
from pathlib import Path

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


def cls(name: str, agents: str, planner: str) -> float | None:
    """The planner's CLS on a row: its own report, or a baseline in another planner's report."""
    for path in sorted(HERE.glob(f"{name}-{agents}-*.json")):
        report = json.loads(path.read_text())
        if report["planner"] == planner:
            return report["cls"]
        if planner in report["baselines"]:
            return report["baselines"][planner]["cls"]
    return None


def main() -> None:
    print("| scenarios | score | " + " | ".join(PLANNERS) + " |")
    print("| --- | --- |" + " ---: |" * len(PLANNERS))
    for label, name, agents, score in ROWS:
        cells = [cls(name, agents, p) for p in PLANNERS]
        text = ["-" if c is None else f"{c:.3f}" for c in cells]
        print(f"| {label} | {score} | " + " | ".join(text) + " |")


if __name__ == "__main__":
    main()
