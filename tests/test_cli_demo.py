"""`python -m trace_pace_addon demo`: the built-in scene end to end, as `make demo` runs it."""
import numpy as np
from pxr import Usd, UsdSkel

from trace_pace_addon.cli import main
from trace_pace_addon.metrics import agent_collision_rate
from trace_pace_addon.result import CrowdResult
from trace_pace_addon.scene import CrowdScene


def test_demo_writes_scene_result_plots_and_usd(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    assert "orca: end-to-last-waypoint" in printed and "trace: end-to-last-waypoint" in printed
    scene = CrowdScene.from_json(tmp_path / "scene.json")
    result = CrowdResult.load(tmp_path / "result.npz")
    assert result.agent_ids == scene.agent_ids and result.planner == "trace" and result.has_motion
    # the bundled TRACE model brings the crowd to its waypoints without collisions (seeded; 3 seeds of
    # docs/results/trace_scenes.md: mean end distance 0.43 m, no collisions)
    goals = np.array([a.waypoints[-1].position for a in scene.agents])
    ends = np.linalg.norm(result.plan_positions[:, -1] - goals, axis=-1)
    assert ends.mean() < 1.0 and agent_collision_rate(result.plan_positions, scene.radii()) == 0
    assert result.motion["root_positions"].shape[1] == int(scene.duration * scene.fps) + 1
    for png in ("plan.png", "plan_orca.png"):
        assert (tmp_path / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    stage = Usd.Stage.Open(str(tmp_path / "crowd.usdc"))
    skeletons = [p for p in stage.Traverse() if p.IsA(UsdSkel.Skeleton)]
    assert len(skeletons) == len(scene.agents)

    # The full system: TRACE replanning every 2 s from PACER-style humanoids simulated in MuJoCo.
    assert scene.terrain is not None  # the demo walks up a ramp
    physics = CrowdResult.load(tmp_path / "result_physics.npz")
    assert physics.planner == "trace" and physics.motion["root_positions"].shape == result.motion["root_positions"].shape
    assert physics.extras["physics_fell"].shape == (len(scene.agents),)
    assert "physics: " in printed and "closed loop" in printed
    np.testing.assert_allclose(physics.plans.start_times, [0, 2, 4, 6, 8])  # the plan at 8 s reaches the end
    assert (tmp_path / "preview_physics.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    stage = Usd.Stage.Open(str(tmp_path / "crowd_physics.usdc"))
    assert len([p for p in stage.Traverse() if p.IsA(UsdSkel.Skeleton)]) == len(scene.agents)
