"""The ablation command: every row of prior × refinement × input, its three outputs, resuming, bad input."""

from __future__ import annotations

import json

import pytest

from optigrasp.cli import main
from optigrasp.evaluation.ablation import INPUTS, PRIORS, REFINEMENTS, AblationConfig
from optigrasp.errors import InvalidConfig
from optigrasp.objects import object_names

FIELDS = {"prior", "refine", "input", "n_grasps", "fc_success", "seed_success", "penetration_depth_mm", "penetration_le_1mm",
          "penetration_volume_cm3", "self_penetration_mm", "epsilon", "coverage", "diversity_joint_std_rad", "seconds_per_grasp",
          "ipopt_iterations_per_grasp"}


@pytest.mark.slow
def test_quick_ablation_on_one_object_writes_every_row_and_resumes(tmp_path, capsys):
    name = object_names("validation")[0]
    out = tmp_path / "ablation"
    argv = ["ablation", "--quick", "--objects", name, "--per-object", "2", "--sampling-attempts", "20", "--out", str(out)]
    assert main(argv) == 0
    report = json.loads((out / "ablation.json").read_text())
    rows = report["rows"]
    assert {(r["prior"], r["refine"], r["input"]) for r in rows} == {(p, r, i) for p in PRIORS for r in REFINEMENTS for i in INPUTS}
    assert len(rows) == len(PRIORS) * len(REFINEMENTS) * len(INPUTS)
    for r in rows:
        assert set(r) >= FIELDS
    cvae = [r for r in rows if r["prior"] == "cvae"]
    assert all(r["n_grasps"] == 2 and 0 <= r["fc_success"] <= 1 for r in cvae)
    nlp = [r for r in cvae if r["refine"].endswith("nlp")]
    assert all(r["ipopt_iterations_per_grasp"] > 0 for r in nlp)
    assert all(r["ipopt_iterations_per_grasp"] is None for r in cvae if not r["refine"].endswith("nlp"))
    assert report["provenance"]["commit"] is None or len(report["provenance"]["commit"]) >= 7
    md = (out / "ablation.md").read_text()
    for title in ("Table I", "Table II", "Table III"):
        assert title in md
    assert md.count("| cvae | learned x2 |") >= 2
    for png in ("success_vs_seconds.png", "penetration.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    units = sorted((out / "units").glob("*.json"))
    assert len(units) == len(INPUTS)
    stamps = [u.stat().st_mtime_ns for u in units]
    assert main(argv) == 0  # resumed: every unit is read back, none is run again
    assert [u.stat().st_mtime_ns for u in units] == stamps
    assert json.loads((out / "ablation.json").read_text())["rows"] == rows
    argv[argv.index("--per-object") + 1] = "3"
    capsys.readouterr()
    assert main(argv) == 2  # another configuration in the same folder
    assert "other settings" in capsys.readouterr().err


def test_bad_ablation_inputs_are_refused(tmp_path, capsys):
    assert main(["ablation", "--objects", "no_such_object", "--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("optigrasp: error:") and "no_such_object" in err and len(err.splitlines()) == 1
    with pytest.raises(InvalidConfig, match="refinements"):
        AblationConfig(objects=("a",), refinements=("learned x4",))
    with pytest.raises(InvalidConfig, match="at least one object"):
        AblationConfig(objects=())


def test_an_input_nothing_can_plan_on_is_recorded_as_skipped(monkeypatch, allegro):
    """A depth view of one face of a box is flat: every row of that unit is empty, and the reason kept."""
    import numpy as np

    from optigrasp.evaluation import ablation

    flat = np.c_[np.random.default_rng(0).uniform(-0.05, 0.05, (500, 2)), np.zeros(500)]
    monkeypatch.setattr(ablation, "_input_cloud", lambda name, kind, config: (flat, np.eye(4), False))
    config = AblationConfig(objects=("box_v02",))
    unit = ablation.run_unit(allegro, "box_v02", "PO", config)
    assert "planar" in unit["skipped"]
    assert len(unit["rows"]) == len(PRIORS) * len(REFINEMENTS) and all(r["n"] == 0 for r in unit["rows"])
    rows = ablation.summarize([unit], config)
    assert all(r["n_grasps"] == 0 and r["fc_success"] is None for r in rows if r["input"] == "PO")
