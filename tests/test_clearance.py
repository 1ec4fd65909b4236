"""Physics plans keep the wider clearance simulated bodies need (clearance.py), without changing the scene."""
import numpy as np
import pytest

from trace_pace_addon import loop, pipeline
from trace_pace_addon.clearance import PHYSICS_CLEARANCE, WithClearance, widened
from trace_pace_addon.orca import OrcaPlanner
from trace_pace_addon.plan_follower import PlanFollower
from trace_pace_addon.scene import CrowdScene


def head_on(obstacle=None) -> CrowdScene:
    """Two agents walking straight at each other along y = 0 (one 1 cm off the line, so they pass)."""
    spec = {"version": 1, "duration": 8.0, "fps": 30, "seed": 0,
            "agents": [{"id": "a", "position": [-5.0, 0.0], "heading": 0.0, "speed": 1.3,
                        "waypoints": [{"position": [5.0, 0.0]}]},
                       {"id": "b", "position": [5.0, 0.01], "heading": np.pi, "speed": 1.3,
                        "waypoints": [{"position": [-5.0, 0.01]}]}]}
    if obstacle:
        spec["obstacles"] = [{"polygon": obstacle, "height": 2.0}]
    return CrowdScene.from_dict(spec)


def closest(result) -> float:
    return float(np.linalg.norm(result.plan_positions[0] - result.plan_positions[1], axis=1).min())


def test_widened_raises_every_disc_but_not_into_an_obstacle_at_the_start():
    box = [[-5.2, 0.35], [-4.8, 0.35], [-4.8, 1.0], [-5.2, 1.0]]  # 0.35 m beside agent a's start
    scene = head_on(box)
    wide = widened(scene, 0.45)
    assert wide.radii() == pytest.approx([0.35, 0.45])
    assert scene.radii() == pytest.approx([0.3, 0.3])  # the scene itself is untouched
    assert widened(scene, 0.0).radii() == pytest.approx([0.3, 0.3])  # never narrower than the scene's


def test_planning_with_the_clearance_keeps_passing_agents_further_apart():
    scene = head_on()
    plain = loop.run(scene, OrcaPlanner(), PlanFollower())
    wide = loop.run(scene, WithClearance(OrcaPlanner(), scene, PHYSICS_CLEARANCE), PlanFollower())
    assert closest(plain) < 0.75  # 0.3 m discs pass about 0.6 m apart
    assert closest(wide) > 2 * PHYSICS_CLEARANCE - 0.05
    # the loop's record is the scene's own: the same agents and waypoints, reached by both
    assert np.isfinite(wide.waypoints.reached_times).all()
    assert wide.agent_ids == scene.agent_ids


def test_physics_runs_plan_with_the_clearance_and_a_bad_one_is_refused(monkeypatch):
    seen = {}
    real_run = loop.run

    class NoPhysics:  # stands in for the simulator: the test is about what the planner is given
        progress_share = 0.5

        def __init__(self, scene, policy_path=None):
            pass

        def extras(self):
            return {}

    def fake_run(scene, planner, follower, replan_every, progress=None):
        seen["radii"] = planner.scene.radii()
        return real_run(scene, planner, PlanFollower(), replan_every)

    import trace_pace_addon.pace.follow as follow
    monkeypatch.setattr(follow, "PhysicsFollower", NoPhysics)
    monkeypatch.setattr(loop, "run", fake_run)
    pipeline.run_pipeline(head_on(), "orca", "physics")
    assert seen["radii"] == pytest.approx([PHYSICS_CLEARANCE] * 2)
    pipeline.run_pipeline(head_on(), "orca", "physics", clearance=0.0)
    assert seen["radii"] == pytest.approx([0.3, 0.3])
    with pytest.raises(pipeline.PipelineError, match="clearance: 1.5 m"):
        pipeline.run_pipeline(head_on(), "orca", "physics", clearance=1.5)
