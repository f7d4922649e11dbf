"""The optigrasp command: the demo writes pictures; bad input is one line and exit status 2."""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from tests.fixtures import JUDGE_CASES


def run(*args, **kw):
    return subprocess.run([sys.executable, "-m", "optigrasp.cli", *args], capture_output=True, text=True, env={**os.environ, "MUJOCO_GL": "egl"}, **kw)


@pytest.mark.slow
def test_demo_plans_judges_and_draws(tmp_path):
    from PIL import Image

    r = run("demo", "--object", "box_v00", "--num", "2", "--out", str(tmp_path), "--width", "320", "--height", "240")
    assert r.returncode == 0, r.stderr
    assert "planning 2 allegro grasps for box_v00 from one depth view" in r.stdout
    assert "judged on the true mesh:" in r.stdout
    img = np.asarray(Image.open(tmp_path / "box_v00.png"))
    assert img.shape[2] == 3 and img.shape[0] >= 100
    # the hand (dark) and the backdrop (light) are both in the picture
    assert (img.mean(axis=2) < 60).mean() > 0.01 and (img.mean(axis=2) > 150).mean() > 0.2


def test_demo_of_an_unknown_object_is_one_line(tmp_path):
    r = run("demo", "--object", "teapot", "--out", str(tmp_path / "d"))
    assert r.returncode == 2 and "unknown object 'teapot'" in r.stderr and not (tmp_path / "d").exists()


def test_unknown_hand_is_one_line():
    r = run("hands", "show", "barrett")
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == ["optigrasp: error: unknown hand 'barrett'; known hands: allegro, leap, shadow"]


def test_hands_list():
    r = run("hands", "list")
    assert r.returncode == 0 and r.stdout.split() == ["allegro", "leap", "shadow"]


def test_output_into_a_closed_pipe_is_not_an_error():
    """`optigrasp objects list | head -1`: the reader goes away before the output is written."""
    proc = subprocess.Popen([sys.executable, "-c", "import sys; from optigrasp.cli import main; sys.exit(main(['objects', 'list']))"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # nobody reads: the first write fails with EPIPE
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err.decode()
    assert b"Traceback" not in err


def test_refine_writes_the_refined_grasps(tmp_path):
    """`optigrasp refine`: one refined grasp per input grasp, in a grasp file the judge reads."""
    import shutil

    from optigrasp import GraspSet

    cases = JUDGE_CASES
    g = GraspSet.load(cases / "allegro_cyl.npz").subset(slice(0, 2))
    src = g.save(tmp_path / "coarse.npz")
    shutil.copy(cases / "cyl6x12.obj", tmp_path / "cyl.obj")
    r = run("refine", str(src), "--object", str(tmp_path / "cyl.obj"), "--set", "max_outer=3")
    assert r.returncode == 0, r.stderr
    out = GraspSet.load(tmp_path / "coarse.refined.npz")
    assert len(out) == 2 and out.hand == "allegro"
    assert set(out.status.tolist()) <= {"ok", "penetration", "solver_failed", "no_contact"}
    assert out.meta["refinement"]["config"]["max_outer"] == 3
    assert out.pregrasp_joints.shape == out.squeeze_joints.shape == (2, 16)
    assert "refined grasps:" in r.stdout


def test_refine_with_a_bad_config_is_one_line(tmp_path):
    r = run("refine", str(tmp_path / "none.npz"), "--object", "mug_v00", "--set", "lambda_foo=1")
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == ["optigrasp: error: unknown RefineConfig field(s): lambda_foo"]
    r = run("refine", str(tmp_path / "none.npz"), "--object", "mug_v00", "--set", "max_outer")
    assert r.returncode == 2 and r.stderr.strip().splitlines() == ["optigrasp: error: --set takes NAME=VALUE; got 'max_outer'"]


def test_eval_of_joints_outside_their_limits_is_one_line(tmp_path):
    from optigrasp import GraspSet

    g = GraspSet.load(JUDGE_CASES / "allegro_sphere.npz").subset([0])
    joints = np.array(g.joints)
    joints[0, 5] = 10.0
    bad = GraspSet(**{**{f: getattr(g, f) for f in ("hand", "joint_names", "wrist_pos", "wrist_quat", "pregrasp_wrist_pos",
                                                   "pregrasp_wrist_quat", "pregrasp_joints", "squeeze_joints", "score", "status")},
                      "joints": joints})
    path = bad.save(tmp_path / "bad.npz")
    r = run("eval", str(path), "--object", str(JUDGE_CASES / "sphere6cm.obj"))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("optigrasp: error: joints of grasp 0 puts joint") and "outside its limits" in lines[0]


@pytest.mark.parametrize("command", ["eval", "refine"])
def test_a_mesh_in_millimetres_is_one_line(tmp_path, command):
    import trimesh

    path = tmp_path / "box_mm.obj"
    trimesh.creation.box([100.0, 100.0, 100.0]).export(path)
    r = run(command, str(JUDGE_CASES / "allegro_sphere.npz"), "--object", str(path), "--out" if command == "refine" else "--json",
            *([str(tmp_path / "out.npz")] if command == "refine" else []))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "mesh spans 100 m" in lines[0] and "millimetres" in lines[0]


def one_line_error(r, contains: str):
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("optigrasp: error: ") and contains in lines[0], r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize("args,contains", [
    (["hands", "show"], "give a hand name"),
    (["objects", "path"], "give an object name"),
    (["datagen", "--objects", "train", "--per-object", "0", "--out", "x"], "--per-object: must be at least 1"),
    (["render", "g.npz", "--object", "o", "--out", "p.png", "--grid", "-2"], "--grid: must be at least 1"),
    (["render", "g.npz", "--object", "o", "--out", "p.png", "--grid", "0"], "--grid: must be at least 1"),
    (["render", "g.npz", "--object", "o", "--out", "p.png", "--width", "0"], "--width: must be at least 1"),
    (["render", "g.npz", "--object", "o", "--out", "p.png", "--width", "-5"], "--width: must be at least 1"),
    (["eval", "g.npz", "--object", "o", "--workers", "0"], "--workers: must be at least 1"),
    (["hands", "nonsense"], "invalid choice"),
])
def test_bad_arguments_are_one_line_with_status_2(tmp_path, args, contains):
    one_line_error(run(*args, cwd=tmp_path), contains)


def test_demo_with_a_bad_width_leaves_no_folder(tmp_path):
    one_line_error(run("demo", "--width", "0", "--out", str(tmp_path / "demo")), "--width: must be at least 1")
    assert not (tmp_path / "demo").exists()


def test_render_errors_are_one_line(tmp_path):
    from optigrasp import GraspSet

    g = GraspSet.load(JUDGE_CASES / "allegro_sphere.npz")
    (tmp_path / "file").write_text("a regular file")
    sphere = str(JUDGE_CASES / "sphere6cm.obj")
    r = run("render", str(JUDGE_CASES / "allegro_sphere.npz"), "--object", sphere, "--out", str(tmp_path / "file" / "p.png"),
            "--width", "64", "--height", "48")
    one_line_error(r, "file")
    empty = g.subset(np.zeros(len(g), dtype=bool)).save(tmp_path / "empty.npz")
    one_line_error(run("render", str(empty), "--object", sphere, "--out", str(tmp_path / "p.png")), "holds no grasps")


@pytest.mark.slow
def test_ctrl_c_with_two_workers_is_one_line(tmp_path):
    """Ctrl-C reaches the whole process group: the workers stay quiet, the command says one line."""
    import signal
    import time

    from optigrasp import GraspSet

    g = GraspSet.load(JUDGE_CASES / "allegro_sphere.npz")
    path = GraspSet.concatenate([g] * 40).save(tmp_path / "many.npz")  # 480 grasps: minutes of judging
    proc = subprocess.Popen([sys.executable, "-m", "optigrasp.cli", "eval", str(path), "--object", str(JUDGE_CASES / "sphere6cm.obj"),
                             "--workers", "2"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            env={**os.environ, "MUJOCO_GL": "egl"},
                            # a suite started in the background of a shell without job control inherits SIGINT
                            # ignored, and Python then keeps ignoring it: the command gets the default back
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    children = pathlib.Path(f"/proc/{proc.pid}/task/{proc.pid}/children")
    deadline = time.monotonic() + 90.0
    while len(children.read_text().split()) < 2 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    assert proc.poll() is None, "the judging ended before it could be interrupted"
    time.sleep(2.0)  # both workers are judging by now
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert err.strip().splitlines() == ["optigrasp: interrupted"], err
    assert not (tmp_path / "many.judge.npz").exists()
