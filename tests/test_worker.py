"""The engine worker process: JSON-lines protocol, exit codes, errors, cancelling; and the add-on's client for it."""
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from trace_pace_addon.result import CrowdResult

REPO = Path(__file__).resolve().parents[1]


def _client():
    """operators/worker_client.py without its package (whose __init__ needs bpy)."""
    spec = importlib.util.spec_from_file_location("worker_client", REPO / "operators" / "worker_client.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _scene(tmp_path, agents, duration=4.0, obstacles=()):
    path = tmp_path / "scene.json"
    path.write_text(json.dumps({"version": 1, "duration": duration, "fps": 30, "seed": 3, "agents": agents,
                                "obstacles": list(obstacles)}))
    return path


def _worker(*args, cwd):
    proc = subprocess.run([sys.executable, "-m", "trace_pace_addon.worker", *map(str, args)], capture_output=True,
                          text=True, cwd=str(cwd), timeout=120)
    lines = [json.loads(ln) for ln in proc.stdout.splitlines() if ln.strip()]
    return proc.returncode, lines


TWO = [{"id": "a", "position": [0, 0], "waypoints": [{"position": [4, 0]}]},
       {"id": "b", "position": [4, 1], "heading": 3.1, "waypoints": [{"position": [0, 1]}]}]


def test_plan_animate_bodies_usd(tmp_path):
    scene = _scene(tmp_path, TWO)
    code, lines = _worker("--scene", scene, "--out", "r.npz", "--motion", "kinematic", "--bodies",
                          "--usd", "c.usda", cwd=tmp_path)
    assert code == 0, lines
    progress = [ln["progress"] for ln in lines if "progress" in ln]
    assert progress and progress == sorted(progress) and progress[-1] == 1.0
    assert all(isinstance(ln.get("message"), str) for ln in lines[:-1])
    assert lines[-1] == {"result": str(tmp_path / "r.npz")}
    result = CrowdResult.load(tmp_path / "r.npz")
    assert result.agent_ids == ["a", "b"] and result.has_motion
    n, f = result.motion["root_positions"].shape[:2]
    b = result.bodies
    assert b.rest_joints.shape == (2, 24, 3) and b.has_mesh
    assert b.vertices.shape[0] == 2 and b.vertices.shape[2] == 3
    assert np.allclose(b.joint_weights.sum(axis=1), 1.0, atol=1e-5)
    assert not [k for k in result.extras if k.startswith("bake_")]  # typed, not an untyped extra
    # each agent's own body: the engine's rest skeleton and mesh of its body shape
    from trace_pace_addon.motion.body import BodyShape, body_mesh, rest_joint_positions
    shape = BodyShape.from_array(result.motion["body_shapes"][1])
    np.testing.assert_allclose(b.rest_joints[1], rest_joint_positions(shape), atol=1e-6)
    np.testing.assert_allclose(b.vertices[1], body_mesh(shape)[0], atol=1e-6)
    assert "SkelAnimation" in (tmp_path / "c.usda").read_text()

    # USD from an existing result, no re-planning.
    code, lines = _worker("--from-result", "r.npz", "--out", "again.npz", "--usd", "d.usdc", cwd=tmp_path)
    assert code == 0 and (tmp_path / "d.usdc").stat().st_size > 1000, lines
    np.testing.assert_array_equal(CrowdResult.load(tmp_path / "again.npz").bodies.vertices, b.vertices)  # kept

    # On a scene's frames: resampled to 24 fps, numbered from 1001 (no result file needed for that).
    code, lines = _worker("--from-result", "r.npz", "--usd", "e.usda", "--fps", 24, "--frame-start", 1001,
                          cwd=tmp_path)
    assert code == 0 and lines[-1] == {"result": str(tmp_path / "e.usda")}, lines
    from pxr import Usd
    stage = Usd.Stage.Open(str(tmp_path / "e.usda"))
    last = 1001 + int(np.floor((f - 1) / 30.0 * 24 + 1e-9))
    assert stage.GetTimeCodesPerSecond() == 24 and (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (1001, last)
    anim = [p for p in stage.Traverse() if p.GetTypeName() == "SkelAnimation"][0]
    times = anim.GetAttribute("translations").GetTimeSamples()
    assert times[0] == 1001 and times[-1] == last and len(times) == last - 1000
    root = np.array(anim.GetAttribute("translations").Get(1001 + 4))[0]  # t = 4/24 s = source frame 5
    assert np.allclose(root, result.motion["root_positions"][0, 5], atol=1e-4)

    # Motion for the plans of an earlier result instead of planning again: the same paths.
    plan_only = CrowdResult(agent_ids=result.agent_ids, plan_dt=result.plan_dt, plan_positions=result.plan_positions,
                            plan_headings=result.plan_headings)
    plan_only.save(tmp_path / "plan.npz")
    code, lines = _worker("--scene", scene, "--plan-from", "plan.npz", "--out", "m.npz", "--motion", "kinematic",
                          cwd=tmp_path)
    assert code == 0 and "animating the current plan" in [ln.get("message") for ln in lines], lines
    again = CrowdResult.load(tmp_path / "m.npz")
    assert np.allclose(again.plan_positions, result.plan_positions)
    assert np.allclose(again.motion["root_positions"], result.motion["root_positions"], atol=1e-5)
    # the plans of a result with bodies: those were the earlier motion's, so without --bodies there are none
    code, lines = _worker("--scene", scene, "--plan-from", "r.npz", "--out", "m2.npz", "--motion", "kinematic",
                          cwd=tmp_path)
    assert code == 0 and CrowdResult.load(tmp_path / "m2.npz").bodies is None, lines
    code, lines = _worker("--scene", scene, "--plan-from", "plan.npz", "--out", "p.npz", "--motion", "physics",
                          cwd=tmp_path)
    assert code == 1 and "only kinematic" in lines[-1]["error"] and not (tmp_path / "p.npz").exists()


def test_errors_are_one_json_line_and_leave_no_files(tmp_path):
    wall = {"polygon": [[-1, -1], [1, -1], [1, 1], [-1, 1]], "height": 2.0}
    scene = _scene(tmp_path, TWO, obstacles=[wall])
    code, lines = _worker("--scene", scene, "--out", "r.npz", cwd=tmp_path)
    assert code == 1 and lines == [{"error": "agents[0] (id 'a').position: inside an obstacle (obstacles[0])"}]
    assert not (tmp_path / "r.npz").exists()

    code, lines = _worker("--scene", tmp_path / "missing.json", "--out", "r.npz", cwd=tmp_path)
    assert code == 1 and "does not exist" in lines[-1]["error"]
    code, lines = _worker("--out", "r.npz", cwd=tmp_path)
    assert code == 1 and lines[-1]["error"].startswith("worker arguments:")
    code, lines = _worker("--scene", _scene(tmp_path, TWO), "--out", "r.npz", "--bodies", cwd=tmp_path)
    assert code == 1 and "--bodies needs motion" in lines[-1]["error"] and not (tmp_path / "r.npz").exists()
    code, lines = _worker("--scene", _scene(tmp_path, TWO), "--out", "r.npz", "--motion", "kinematic",
                          "--usd", "c.abc", cwd=tmp_path)
    assert code == 1 and ".usd" in lines[-1]["error"] and not (tmp_path / "r.npz").exists()


def test_client_follows_progress_and_cancel_leaves_nothing(tmp_path):
    client = _client()
    assert client.resolve_interpreter() == sys.executable  # this venv has the engine's dependencies
    job = client.WorkerJob(sys.executable, ["--scene", _scene(tmp_path, TWO), "--out", tmp_path / "ok.npz"], tmp_path)
    seen = []
    job.wait(on_progress=lambda f, m: seen.append(f))
    assert job.result == str(tmp_path / "ok.npz") and job.error is None and not job.cancelled
    assert job.fraction == 1.0

    many = [{"id": f"p{i}", "position": [i % 20 * 1.5, i // 20 * 1.5], "waypoints": [{"position": [50, 50]}]}
            for i in range(200)]
    job = client.WorkerJob(sys.executable, ["--scene", _scene(tmp_path, many, duration=600.0),
                                            "--out", tmp_path / "big.npz"], tmp_path)
    while job.fraction <= 0.0 and not job.poll(timeout=0.5):
        pass
    assert not job.done, "the long job finished before it could be cancelled"
    job.cancel()
    assert job.done and job.cancelled and job.result is None and job.process.returncode == 2
    assert not list(tmp_path.glob("big*"))

    job = client.WorkerJob(sys.executable, ["--scene", tmp_path / "nope.json", "--out", tmp_path / "x.npz"], tmp_path)
    job.wait()
    assert job.error and "does not exist" in job.error


def test_missing_interpreter_and_dependencies_are_named(tmp_path):
    client = _client()
    try:
        client.resolve_interpreter(str(tmp_path / "no_python"))
        raise AssertionError("accepted a missing interpreter")
    except client.WorkerError as e:
        assert "no_python" in str(e) and "not an executable" in str(e)
    bare = tmp_path / "bare"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(bare)], check=True)
    try:
        client.resolve_interpreter(str(bare / "bin" / "python"))
        raise AssertionError("accepted an interpreter without the engine's dependencies")
    except client.WorkerError as e:
        assert "lacks numpy" in str(e) and "torch" in str(e)


def test_physics_motion_with_bodies_and_summary_and_missing_policy(tmp_path):
    from trace_pace_addon.pace.follow import EVENT_KINDS, physics_summary
    scene = _scene(tmp_path, TWO, duration=2.0)
    code, lines = _worker("--scene", scene, "--out", "p.npz", "--motion", "physics", "--bodies", cwd=tmp_path)
    assert code == 0, lines
    # the stage's progress, naming the plan it follows
    assert any(ln.get("message", "").startswith("following plan 1, 0.0 s: physics ") for ln in lines), lines
    result = CrowdResult.load(tmp_path / "p.npz")
    x = result.extras
    assert x["physics_fell"].shape == (2,) and result.bodies.rest_joints.shape == (2, 24, 3)
    assert [str(s) for s in x["physics_summary"]] == physics_summary(x, result.agent_ids)
    assert [str(k) for k in x["physics_event_kinds"]] == list(EVENT_KINDS)

    code, lines = _worker("--scene", scene, "--out", "q.npz", "--motion", "physics", "--policy",
                          tmp_path / "nope.pt", cwd=tmp_path)
    assert code == 1 and str(tmp_path / "nope.pt") in lines[-1]["error"], lines
    assert not (tmp_path / "q.npz").exists()
    code, lines = _worker("--scene", scene, "--out", "q.npz", "--motion", "physics", "--clearance", "2",
                          cwd=tmp_path)
    assert code == 1 and lines[-1]["error"].startswith("clearance: 2 m is outside"), lines
    assert not (tmp_path / "q.npz").exists()
