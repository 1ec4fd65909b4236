"""TRACE's closed loop with physics over terrain is guided by the tracker's task value by default (flat scenes
are not: the value knows only the ground); the flag turns it off or on."""
import numpy as np
import pytest

from trace_pace_addon import cli, pipeline
from trace_pace_addon.pace import value
from trace_pace_addon.scene import CrowdScene
from test_speed_cap import RecordingFollower


def small_scene(terrain: bool = False) -> CrowdScene:
    data = {"version": 1, "duration": 2.0, "fps": 30, "seed": 0, "agents": [
        {"id": "a", "position": [0.0, 0.0], "waypoints": [{"position": [6.0, 0.0]}]},
        {"id": "b", "position": [0.0, 3.0], "waypoints": [{"position": [6.0, 3.0]}]}]}
    if terrain:  # a ramp rising 0.1 m per metre eastwards
        data["terrain"] = {"heights": [[0.1 * x for x in range(-2, 11)]] * 9, "origin": [-2.0, -2.0], "cell": 1.0}
    return CrowdScene.from_dict(data)


@pytest.fixture
def valued(monkeypatch):
    """Counts the calls of the task value; physics replaced by executing the plans."""
    import trace_pace_addon.pace.follow as follow
    monkeypatch.setattr(follow, "PhysicsFollower", RecordingFollower)
    calls = []
    original = value.ValueGuidance.__call__

    def counting(self, plans):
        calls.append(1)
        return original(self, plans)
    monkeypatch.setattr(value.ValueGuidance, "__call__", counting)
    return calls


def test_value_guidance_is_on_for_the_closed_loop_over_terrain_and_can_be_turned_off(valued):
    from trace_pace_addon.pace.follow import physics_summary
    on = pipeline.run_pipeline(small_scene(terrain=True), "trace", "physics")
    assert valued, "the default closed loop over terrain never asked the task value"
    assert any("task value" in line for line in physics_summary(on.extras, on.agent_ids))
    valued.clear()
    off = pipeline.run_pipeline(small_scene(terrain=True), "trace", "physics", planner_options={"value_guidance": False})
    assert not valued and "value_guidance" not in off.extras
    assert not any("task value" in line for line in physics_summary(off.extras, off.agent_ids))


def test_flat_scenes_plan_without_it_unless_asked(valued):
    flat = pipeline.run_pipeline(small_scene(), "trace", "physics")
    assert not valued and "value_guidance" not in flat.extras
    asked = pipeline.run_pipeline(small_scene(), "trace", "physics", planner_options={"value_guidance": True})
    assert valued and bool(asked.extras["value_guidance"])


def test_the_cli_turns_it_off_and_refuses_it_without_physics(valued, tmp_path, capsys):
    path = tmp_path / "scene.json"
    small_scene(terrain=True).to_json(path)
    args = ["animate", str(path), "--planner", "trace", "--out", str(tmp_path / "r.npz")]
    assert cli.main(args + ["--motion", "physics", "--no-value-guidance"]) == 0 and not valued
    assert cli.main(args + ["--motion", "kinematic", "--value-guidance"]) != 0
    assert "value guidance: needs --planner trace and --motion physics" in capsys.readouterr().err
    assert np.load(tmp_path / "r.npz", allow_pickle=False) is not None  # the first run's result stands
