"""The repository keeps its promises: CI runs the README's test command, installs pin what they
must, results say what produced them."""

from __future__ import annotations

import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]


def readme_commands():
    text = (ROOT / "README.md").read_text()
    return re.findall(r"```sh\n(.*?)\n```", text, flags=re.S)


def test_ci_runs_the_readme_test_command():
    test_cmd = [c for c in readme_commands() if "pytest" in c]
    assert len(test_cmd) == 1
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert test_cmd[0].strip() in [line.strip() for line in ci]


def test_torch_is_pinned_for_installs():
    constraints = (ROOT / "constraints.txt").read_text()
    assert "torch==2.13.0" in constraints and "mujoco==4.0.1" in constraints
    for cmd in readme_commands():
        if "pip install" in cmd:
            assert "-c constraints.txt" in cmd


def test_results_record_what_produced_them():
    """provenance(): package versions, the commit and the machine, CPU model included (libraries
    pick their numerical kernels by CPU, so a result's last digits depend on it), as JSON."""
    import json

    from optigrasp.provenance import provenance

    record = json.loads(json.dumps(provenance({"seed": 3})))
    assert record["versions"]["casadi"] and record["versions"]["numpy"] and record["config"] == {"seed": 3}
    machine = record["machine"]
    assert isinstance(machine["cpu"], str) and machine["cpu"] and machine["cpus"] >= 1
