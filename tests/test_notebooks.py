"""The notebooks run end to end (nbclient) on small fixtures, and their .ipynb pairs match the
jupytext py:percent sources, so neither can rot."""

import sys
from pathlib import Path

import jupytext
import nbformat
import pytest
from nbclient import NotebookClient

sys.path.insert(0, str(Path(__file__).parent / "helpers"))
import faults

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "notebooks"


def sources(nb) -> list[str]:
    return [c.source.strip() for c in nb.cells]


@pytest.mark.parametrize("name", ["scaling_laws", "inspect_data"])
def test_notebook_runs_and_is_paired(name, monkeypatch):
    nb = jupytext.read(NOTEBOOKS / f"{name}.py")
    paired = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
    assert sources(paired) == sources(nb), (
        f"{name}.ipynb is out of date: jupytext --sync notebooks/{name}.py"
    )
    monkeypatch.setenv(
        "STR2_RESULTS", str(ROOT / "tests" / "fixtures" / "scaling" / "results.jsonl")
    )
    fixtures = ROOT / "tests" / "fixtures" / "scaling"
    monkeypatch.setenv("STR2_SWEEP_RESULTS", str(fixtures / "branches.jsonl"))
    monkeypatch.setenv("STR2_ISOFLOP_RESULTS", str(fixtures / "isoflop.jsonl"))
    monkeypatch.setenv("STR2_BOOTSTRAP", "20")
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    monkeypatch.setenv("XLA_FLAGS", faults.xla_flags(1))
    client = NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(NOTEBOOKS)}}
    )
    client.execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.output_type == "error"]
    assert any(
        o.output_type == "display_data" and "image/png" in o.get("data", {}) for o in outputs
    )
    if name == "scaling_laws":
        text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
        assert "12 finished runs" in text and "alpha_N" in text
        assert "s1_d0_s0" in text and "frontier: N* ~ C^" in text  # the flags table, the frontier
