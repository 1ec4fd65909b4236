"""Re-planning some agents while the others stay locked on their paths (locked.py), the worker's --only and
the CLI's --from-result --only."""
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from trace_pace_addon import locked as L
from trace_pace_addon.cli import main as cli_main
from trace_pace_addon.pipeline import PipelineError, plan, run_pipeline
from trace_pace_addon.result import CrowdResult
from trace_pace_addon.scene import CrowdScene


def crossing(goal_b=(4.0, -4.0), duration=8.0, start_b=(0.0, -4.0)) -> dict:
    """a walks east through the origin, c parallel to it 3 m north; b starts south of the origin."""
    return {"version": 1, "duration": duration, "fps": 30, "seed": 0, "agents": [
        {"id": "a", "position": [-4, 0], "heading": 0, "speed": 1.2, "waypoints": [{"position": [4, 0]}]},
        {"id": "b", "position": list(start_b), "heading": 1.57, "speed": 1.2, "waypoints": [{"position": list(goal_b)}]},
        {"id": "c", "position": [-4, 3], "heading": 0, "speed": 1.2, "waypoints": [{"position": [4, 3]}]}]}


def _closest(result, i, j):
    return float(np.linalg.norm(result.plan_positions[i] - result.plan_positions[j], axis=-1).min())


def test_orca_replans_the_chosen_agent_only_and_it_avoids_the_locked_ones():
    before = plan(CrowdScene.from_dict(crossing()))
    # b's waypoint moved north: its new path crosses a's (both reach the origin at about 3.3 s)
    edited = CrowdScene.from_dict(crossing(goal_b=(0.0, 5.0)))
    after = L.replan(edited, before, ["b"])
    for i in (0, 2):
        assert after.plan_positions[i].tobytes() == before.plan_positions[i].tobytes()
        assert after.plan_headings[i].tobytes() == before.plan_headings[i].tobytes()
    assert np.linalg.norm(after.plan_positions[1, -1] - [0, 5]) < 0.3  # b follows its new waypoint
    assert np.linalg.norm(before.plan_positions[1, -1] - [0, 5]) > 3
    # a, driven along its locked path inside ORCA, is avoided (without it b's simulated 'a' dodged, and b
    # came within 0.30 m of the real a: half the radii)
    assert _closest(after, 1, 0) >= 0.58
    assert list(after.extras["locked_agents"]) == [True, False, True]


def test_trace_keeps_locked_paths_bit_for_bit():
    options = {"samples": 4, "steps": 3}
    before = plan(CrowdScene.from_dict(crossing(duration=4.0)), "trace", planner_options=options)
    after = L.replan(CrowdScene.from_dict(crossing(goal_b=(0.0, 5.0), duration=4.0)), before, ["b"], "trace",
                     planner_options=options)
    for i in (0, 2):
        assert after.plan_positions[i].tobytes() == before.plan_positions[i].tobytes()
    assert not np.allclose(after.plan_positions[1], before.plan_positions[1])


def test_trace_guidance_sees_the_locked_agents_future():
    scene = CrowdScene.from_dict(crossing())
    before = plan(scene)
    lock = L.LockedPaths.from_result(scene, before, ["b"])
    from trace_pace_addon.crowd_state import CrowdState
    from trace_pace_addon.trace import guidance as G
    state = CrowdState.start(scene)
    seen = {}
    objective = G.Objective("probe", 1.0, lambda p: seen.setdefault("p", p).positions.sum((-1, -2)))
    (pinned,), finalise = lock.pin_trace(state, 52, [objective])
    plans = G.Plans(positions=torch.zeros(3, 2, 52, 2), headings=torch.zeros(3, 2, 52), speeds=torch.zeros(3, 2, 52),
                    start=torch.zeros(3, 2), dt=0.1)
    pinned.loss(plans)
    got = seen["p"].positions
    future = torch.as_tensor(before.plan_positions[0, 1:53], dtype=torch.float32)
    assert torch.allclose(got[0, 0], future) and torch.allclose(got[0, 1], future)  # locked: its path, every sample
    assert torch.count_nonzero(got[1]) == 0  # the re-planned agent: its own sample
    assert torch.allclose(finalise(plans).positions[2, 1], torch.as_tensor(before.plan_positions[2, 1:53]))


def test_kinematic_motion_of_locked_agents_is_kept():
    before = run_pipeline(CrowdScene.from_dict(crossing(duration=4.0)), "orca", "kinematic")
    after = L.replan(CrowdScene.from_dict(crossing(goal_b=(0.0, 5.0), duration=4.0)), before, ["b"], motion="kinematic")
    for key in ("root_positions", "joint_quaternions"):
        assert after.motion[key][[0, 2]].tobytes() == before.motion[key][[0, 2]].tobytes()
        assert not np.allclose(after.motion[key][1], before.motion[key][1])


@pytest.mark.parametrize("change, only, message", [
    (dict(start_b=(0.0, -3.0)), ["a"], "b start elsewhere"),
    (dict(duration=3.0), ["a"], "lasts 2.0 s, the scene 3.0 s"),
    ({}, ["x"], "not in the scene: x"),
    ({}, [], "no agent to re-plan"),
])
def test_what_does_not_fit_is_named(change, only, message):
    before = plan(CrowdScene.from_dict(crossing(duration=2.0)))
    with pytest.raises(L.LockError, match=message):
        L.replan(CrowdScene.from_dict(crossing(**{"duration": 2.0, **change})), before, only)


def test_physics_and_other_agents_are_refused():
    before = plan(CrowdScene.from_dict(crossing(duration=2.0)))
    with pytest.raises(PipelineError, match="kinematic motion or none"):
        L.replan(CrowdScene.from_dict(crossing(duration=2.0)), before, ["b"], motion="physics")
    data = crossing(duration=2.0)
    data["agents"][2]["id"] = "d"
    with pytest.raises(L.LockError, match="not the scene's"):
        L.replan(CrowdScene.from_dict(data), before, ["b"])


def test_worker_only_and_cli_from_result_only(tmp_path, capsys):
    (tmp_path / "s0.json").write_text(json.dumps(crossing(duration=6.0)))
    (tmp_path / "s1.json").write_text(json.dumps(crossing(goal_b=(0.0, 5.0), duration=6.0)))
    assert cli_main(["plan", str(tmp_path / "s0.json"), "--out", str(tmp_path / "r0.npz")]) == 0
    proc = subprocess.run([sys.executable, "-m", "trace_pace_addon.worker", "--scene", "s1.json", "--plan-from",
                           "r0.npz", "--only", "b", "--motion", "kinematic", "--out", "r1.npz"],
                          capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    r0, r1 = CrowdResult.load(tmp_path / "r0.npz"), CrowdResult.load(tmp_path / "r1.npz")
    assert r1.plan_positions[[0, 2]].tobytes() == r0.plan_positions[[0, 2]].tobytes() and r1.has_motion
    assert _closest(r1, 1, 0) >= 0.58
    assert cli_main(["plan", str(tmp_path / "s1.json"), "--from-result", str(tmp_path / "r0.npz"), "--only", "b",
                     "--out", str(tmp_path / "r2.npz")]) == 0
    assert CrowdResult.load(tmp_path / "r2.npz").plan_positions.tobytes() == r1.plan_positions.tobytes()
    assert "planned again: b; the other agents kept from" in capsys.readouterr().out
    assert cli_main(["plan", str(tmp_path / "s1.json"), "--only", "b", "--out", str(tmp_path / "r3.npz")]) == 2
    assert "--only and --from-result go together" in capsys.readouterr().err
