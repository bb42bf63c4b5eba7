"""Every command in the README's code blocks runs as written, in a fresh folder, so the README
cannot drift from the code. The commands run in a sandbox with `configs/`, `results/` and
`tests/` of this checkout, in the README's order (later commands use what earlier ones built),
with these rewrites to keep them short; each keeps the command's modules, flags and paths:

- `.venv/bin/python` -> this interpreter; the install commands run only their last part;
- training: 1 step and no evaluation (evaluate runs next), any ladder size -> ladder-0 (not for a
  committed checkpoint under `results/`);
- evaluate: one batch; proposals: k 8; the sweep: `--backend print`; the fit: 20 bootstrap
  samples; the world report: 8 scenarios; simulate: 1 scenario, 15 steps, no baselines, and
  `--planner str2` as `str2_raw` (its candidates compile for long; tests/test_str2_closed_loop.py runs them)
  with a video, its report, stage times, branches and video checked (`_check_str2_run`);
- the placeholder inputs `path/to/argoverse2` and `path/to/scenarionet` -> the real fixtures;
  `$NUPLAN_DATA_ROOT` and `$NUPLAN_MAPS_ROOT` -> a log and a map the test makes
  (tests/helpers/nuplan_fixture.py; none of its frames is in Val14, so that cache holds none);
- `tensorboard` (a server) is only checked to be named with the extra that installs it.
"""

import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from str2_jax import machine

sys.path.insert(0, str(Path(__file__).parent / "helpers"))
import faults
import nuplan_fixture

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = {
    "path/to/argoverse2": str(ROOT / "tests/fixtures/real/argoverse2"),
    "path/to/scenarionet": str(ROOT / "tests/fixtures/real/nuscenes-mini-scenarionet"),
}


def readme_commands(text: str) -> list[str]:
    """The shell commands of every ```bash block, continuation lines joined."""
    out = []
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        joined = re.sub(r"\\\n\s*", " ", block)
        for line in joined.splitlines():
            line = " ".join(line.split("  #")[0].split())
            if line and not line.startswith("#"):
                out.append(line)
    return out


def rewrite(command: str, made: dict[str, str] | None = None) -> list[str] | None:
    """The command as the test runs it (see the module docstring), with the placeholders of the
    files the test `made` too; None: not run."""
    if "tensorboard --logdir" in command:
        return None
    command = command.split("&&")[-1].strip()  # the install's own part is CI's (.ci/run)
    for placeholder, real in {**FIXTURES, **(made or {})}.items():
        command = command.replace(placeholder, real)
    args = shlex.split(command)
    if args[0].endswith("python"):
        args[0] = sys.executable
    if "pytest" in args:
        return None  # the test command itself: what is running now
    module = args[args.index("-m") + 1] if "-m" in args else ""
    if not any(a.startswith("results/") for a in args):  # a committed checkpoint keeps its size
        args = [re.sub(r"ladder\.py:ladder-\d", "ladder.py:ladder-0", a) for a in args]
    extra = {
        "str2_jax.train": [
            "--config.steps=1",
            "--config.eval.every=-1",
            "--config.log.progress=false",
        ],
        "str2_jax.evaluate": ["--batches", "1"],
        "str2_jax.scaling.sweep": ["--backend", "print"],
        "str2_jax.scaling.fit": ["--bootstrap", "20", "--quiet"],
        "str2_jax.simulate": ["--limit", "1", "--no-baselines", "--steps", "15"],
    }.get(module, [])
    if module in ("str2_jax.train", "str2_jax.evaluate"):
        extra += ["--config.data.synthetic_scenarios=200"]
    if module == "str2_jax.simulate" and "str2" in args:
        args[args.index("str2")] = "str2_raw"  # the same loop; the candidates are tested elsewhere
        extra += ["--video", "str2-video", "--video-limit", "1"]  # checked by `_check_str2_run`
    if module == "str2_jax.proposals":
        args[args.index("--k") + 1] = "8"
    if module == "str2_jax.data.sources.synthetic":
        args[args.index("--num-scenarios") + 1] = "8"
    return args + extra


def test_the_readme_commands_run_as_written(tmp_path):
    text = (ROOT / "README.md").read_text()
    commands = readme_commands(text)
    assert any("str2_jax.train" in c for c in commands) and len(commands) >= 10
    assert '.venv/bin/pip install -e ".[tensorboard]"' in text  # how to get the tensorboard command
    for name in ("configs", "results", "tests"):
        (tmp_path / name).symlink_to(ROOT / name)
    made = {
        "$NUPLAN_DATA_ROOT": str(tmp_path / "nuplan-data"),
        "$NUPLAN_MAPS_ROOT": str(nuplan_fixture.write_maps(tmp_path / "nuplan-maps")),
    }
    nuplan_fixture.write_log(tmp_path / "nuplan-data/nuplan-v1.1/splits/val/log.db")
    env = faults.env(1)
    ran, checked = 0, False
    for command in commands:
        args = rewrite(command, made)
        if args is None:
            continue
        r = subprocess.run(args, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, f"{command}\n{r.stderr[-3000:]}"
        if "str2_jax.train" in args:  # restarted with huge pages where they help (__init__.py)
            assert ("runs without huge pages" in r.stderr) == (not _huge_pages(env)), r.stderr
        if "str2_raw" in args:
            _check_str2_run(tmp_path, args[args.index("--out") + 1], r.stdout)
            checked = True
        ran += 1
    assert ran >= 10 and checked


def _huge_pages(env: dict) -> bool:
    """Whether a CLI started with `env` trains with huge pages here (or cannot tell: no note)."""
    thp = machine.transparent_hugepages()
    restarts = machine.wants_malloc_hugepages(thp, machine.glibc_version(), env)
    return thp is None or restarts or machine.huge_pages(thp, env)


def _check_str2_run(cwd: Path, out: str, stdout: str) -> None:
    """The simulate CLI around a checkpoint (the README's str2 command, run as str2_raw for 15
    steps): its report names the model and its stage times, the branches it took, and a GIF."""
    report = json.loads((cwd / out).read_text())
    assert report["planner"] == "str2_raw" and report["model"]["step"] == 2000
    assert report["per_scenario"][0]["num_samples"] == 15
    stages = report["stage_seconds"]
    assert stages["steps"] == 15 and all(stages[f"{k}_s"] > 0 for k in ("raster", "model", "world"))
    assert report["branches"] == {
        "model_output": 15,
        "candidate": 0,
        "emergency_brake": 0,
        "steps": 15,
    }
    assert "seconds per stage" in stdout
    assert len(list((cwd / "str2-video").glob("*.gif"))) == 1


@pytest.mark.parametrize("command", ["python -m a.b --x \\\n   --y 1", "echo hi  # a comment"])
def test_commands_are_read_whole(command):
    assert readme_commands(f"```bash\n{command}\n```") in (["python -m a.b --x --y 1"], ["echo hi"])
