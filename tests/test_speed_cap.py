"""Physics plans never ask for more than the tracker's training speed (speed_cap.py), on their own paths."""
import json

import numpy as np
import pytest

from trace_pace_addon import cli, loop, pipeline, worker
from trace_pace_addon.orca import OrcaPlanner
from trace_pace_addon.plan_follower import PlanFollower
from trace_pace_addon.progress import Progress
from trace_pace_addon.scene import CrowdScene
from trace_pace_addon.speed_cap import WithSpeedCap, cap_summary, retime, step_speeds, trained_max_speed

DT = 0.1


def distance_to_polyline(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    a, b = line[:-1], line[1:]
    ab = b - a
    rel = points[:, None] - a
    t = np.clip(np.sum(rel * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-12), 0, 1)
    return np.linalg.norm(rel - t[..., None] * ab, axis=-1).min(1)


def bent_plan():
    """Two agents: one on an arc at 3.5 m/s that slows to 1 m/s and stops, one walking 1.2 m/s."""
    t = np.arange(1, 53) * DT
    arc = np.where(t < 2.0, 3.5 * t, 7.0 + np.minimum(t - 2.0, 1.5))  # 3.5 m/s, then 1 m/s, then stands
    fast = np.stack([5 * np.sin(arc / 5), 5 - 5 * np.cos(arc / 5)], -1)  # a circle of radius 5 from the origin
    slow = np.stack([1.2 * t, np.full_like(t, 2.0)], -1)
    positions = np.stack([fast, slow])
    headings = np.stack([arc / 5, np.zeros_like(t)])
    return positions, headings, np.array([[0.0, 0.0], [0.0, 2.0]]), np.zeros(2)


def test_retimed_plan_keeps_its_path_never_exceeds_the_cap_and_catches_up():
    positions, headings, start, start_heading = bent_plan()
    pos, head, speeds, behind = retime(positions, headings, start, start_heading, DT, 2.0)
    assert step_speeds(positions, start, DT)[0].max() > 3.4  # the plan asks for 3.5 m/s
    assert step_speeds(pos, start, DT).max() <= 2.0 + 1e-9 and speeds.max() <= 2.0 + 1e-9
    line = np.concatenate([start[:1], positions[0]])
    assert distance_to_polyline(pos[0], line).max() < 1e-9  # on the plan's own path, only later
    assert np.all(np.diff(behind[0]) < 0.25) and behind[0].max() > 1.0  # it falls behind while the plan is fast
    # ... and covers the rest later: where the plan slows to 1 m/s it catches up and then is the plan again
    assert np.allclose(pos[0, -5:], positions[0, -5:]) and behind[0, -1] == 0.0
    assert np.allclose(head[0, -5:], headings[0, -5:])
    # headings stay the plan's at the same place of the path (here: the circle's tangent)
    arc_now = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(np.concatenate([start[:1], pos[0]]), axis=0), axis=1))])[1:]
    assert np.allclose(head[0], arc_now / 5, atol=0.02)
    # the agent that is already slow enough is returned exactly as planned
    assert np.array_equal(pos[1], positions[1]) and np.array_equal(head[1], headings[1])
    assert not behind[1].any()


def test_a_plan_within_the_cap_is_unchanged():
    positions, headings, start, start_heading = bent_plan()
    pos, head, _, behind = retime(positions, headings, start, start_heading, DT, 4.0)
    assert np.array_equal(pos, positions) and np.allclose(head, headings) and not behind.any()


def test_the_cap_is_the_tracker_files_training_speed():
    assert trained_max_speed({"train_config": json.dumps({"max_speed": 1.6})}) == 1.6
    assert trained_max_speed({}) == 2.0  # a file without its config: the training default


def fast_scene() -> CrowdScene:
    return CrowdScene.from_dict({"version": 1, "duration": 6.0, "fps": 30, "seed": 0, "agents": [
        {"id": "runner", "position": [0.0, 0.0], "speed": 3.5, "waypoints": [{"position": [30.0, 0.0]}]},
        {"id": "walker", "position": [0.0, 3.0], "speed": 1.2, "waypoints": [{"position": [30.0, 3.0]}]}]})


def test_loop_with_the_cap_executes_no_faster_and_records_how_much():
    scene = fast_scene()
    plain = loop.run(scene, OrcaPlanner(horizon=5.2), PlanFollower())
    capped = loop.run(scene, WithSpeedCap(OrcaPlanner(horizon=5.2), 2.0, 2.0), PlanFollower())
    assert step_speeds(plain.plan_positions[:, 1:], plain.plan_positions[:, 0], DT)[0].max() > 3.0
    speeds = step_speeds(capped.plan_positions[:, 1:], capped.plan_positions[:, 0], DT)
    assert speeds.max() <= 2.0 + 1e-4  # float32 positions
    assert np.allclose(speeds[1], step_speeds(plain.plan_positions[:, 1:], plain.plan_positions[:, 0], DT)[1], atol=1e-4)
    asked, behind = capped.extras["speed_cap_planned_top"], capped.extras["speed_cap_behind"]
    assert asked.shape == behind.shape == (2, 2)  # per plan (at 0 s; at 2 s, followed to the end), per agent
    assert asked[:, 0].min() > 3.0 and asked[:, 1].max() < 1.3
    assert behind[:, 0].min() > 2.0 and not behind[:, 1].any()  # 1.5 m/s x 2 s behind per plan
    line = cap_summary({**capped.extras, "speed_cap": np.float32(2.0)}, capped.agent_ids)
    assert "1 of 2 agents (runner)" in line and "3.5" in line


class RecordingFollower(PlanFollower):
    """Stands in for the physics follower: executes each plan and keeps the top speed it was asked for."""
    asked: list = []

    def __init__(self, scene, policy_path=None):
        super().__init__()
        self.n = len(scene.agents)

    def follow(self, plan, state, seconds, progress=None):
        RecordingFollower.asked.append(step_speeds(plan.positions, state.positions[:, -1], plan.dt).max())
        return super().follow(plan, state, seconds, progress)

    def extras(self):
        z = np.zeros(self.n, np.float32)
        return {"physics_fell": np.zeros(self.n, bool), "physics_lost": np.zeros(self.n, bool),
                "physics_assist_force_mean": z, "physics_assist_force_max": z,
                "physics_event_agent": np.zeros(0, np.int32), "physics_event_kind": np.zeros(0, np.int8),
                "physics_event_time": np.zeros(0, np.float32), "physics_event_position": np.zeros((0, 3), np.float32)}


@pytest.fixture
def recording(monkeypatch):
    import trace_pace_addon.pace.follow as follow
    monkeypatch.setattr(follow, "PhysicsFollower", RecordingFollower)
    RecordingFollower.asked = []
    return RecordingFollower.asked


def test_physics_runs_cap_by_default_and_zero_turns_it_off(recording):
    result = pipeline.run_pipeline(fast_scene(), "orca", "physics")  # the bundled tracker's 2.0 m/s
    assert max(recording) <= 2.0 + 1e-6 and float(result.extras["speed_cap"]) == 2.0
    recording.clear()
    result = pipeline.run_pipeline(fast_scene(), "orca", "physics", speed_cap=0)
    assert max(recording) > 3.0 and "speed_cap" not in result.extras
    with pytest.raises(pipeline.PipelineError, match="speed_cap: 30 m/s is outside"):
        pipeline.run_pipeline(fast_scene(), "orca", "physics", speed_cap=30)


def test_the_cli_flag_reaches_the_follower(recording, tmp_path, capsys):
    path = tmp_path / "scene.json"
    fast_scene().to_json(path)
    args = ["animate", str(path), "--planner", "orca", "--motion", "physics", "--out", str(tmp_path / "r.npz")]
    assert cli.main(args + ["--speed-cap", "1.5"]) == 0
    assert max(recording) <= 1.5 + 1e-6
    assert "speed cap 1.50 m/s" in capsys.readouterr().out  # the user is told it happened
    recording.clear()
    assert cli.main(args + ["--speed-cap", "0"]) == 0
    assert max(recording) > 3.0


def test_the_worker_flag_reaches_the_follower(recording, tmp_path):
    path = tmp_path / "scene.json"
    fast_scene().to_json(path)
    base = ["--scene", str(path), "--planner", "orca", "--motion", "physics", "--out", str(tmp_path / "w.npz")]
    assert worker.build_parser().parse_args(base).speed_cap is None  # None: the tracker's own speed
    worker.run(worker.build_parser().parse_args(base + ["--speed-cap", "1.5"]), Progress())
    assert max(recording) <= 1.5 + 1e-6
    summary = [str(s) for s in np.load(tmp_path / "w.npz")["extra_physics_summary"]]
    assert summary[1].startswith("speed cap 1.50 m/s") and "runner" in summary[1]
    recording.clear()
    worker.run(worker.build_parser().parse_args(base + ["--speed-cap", "0"]), Progress())
    assert max(recording) > 3.0


def test_the_open_loop_follows_its_plans_retimed(monkeypatch):
    import trace_pace_addon.pace.follow as follow
    from trace_pace_addon.result import CrowdResult
    seen = {}

    class Stop(Exception):
        pass

    def fake_follow_plans(positions, headings, dt, *args, **kwargs):
        seen["speeds"] = step_speeds(positions[:, 1:], positions[:, 0], dt)
        raise Stop

    monkeypatch.setattr(follow, "follow_plans", fake_follow_plans)
    scene = fast_scene()
    t = np.arange(61) * DT
    path = np.stack([np.stack([3.5 * t, 0 * t], -1), np.stack([1.2 * t, 3 + 0 * t], -1)])
    result = CrowdResult(scene.agent_ids, DT, path, np.zeros((2, 61)))
    with pytest.raises(Stop):
        pipeline.animate(scene, result, "physics")
    assert seen["speeds"].max() <= 2.0 + 1e-4 and np.allclose(seen["speeds"][1], 1.2)
    assert float(result.extras["speed_cap"]) == 2.0
    assert result.extras["speed_cap_planned_top"][0, 0] == pytest.approx(3.5, abs=1e-3)
    assert result.extras["speed_cap_behind"][0, 0] == pytest.approx(1.5 * 6.0, abs=1e-3)  # 21 m planned, 12 m walked
