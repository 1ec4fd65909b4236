import numpy as np
import pytest

from trace_pace_addon import loop
from trace_pace_addon.orca import OrcaPlanner, ccw, plan_orca
from trace_pace_addon.plan_follower import PlanFollower
from trace_pace_addon.progress import Cancelled, Progress
from trace_pace_addon.scene import CrowdScene


def _scene(agents, **kw):
    return CrowdScene.from_dict({"version": 1, "agents": agents, **kw})


WALL = [[-0.5, -4.0], [0.5, -4.0], [0.5, 4.0], [-0.5, 4.0]]  # 1 m thick, 8 m long, across the straight line


def test_walks_around_a_wall_and_reaches_the_waypoint():
    scene = _scene([{"id": "a", "position": [-5, 0.3], "speed": 1.3, "waypoints": [{"position": [5, 0]}]}],
                   duration=20.0, obstacles=[{"polygon": WALL}])
    pos, head = plan_orca(scene)
    assert pos.shape == (1, 201, 2) and head.shape == (1, 201)
    np.testing.assert_allclose(pos[0, 0], [-5, 0.3])
    inside_wall = (np.abs(pos[0, :, 0]) < 0.5 + 0.3 - 0.05) & (np.abs(pos[0, :, 1]) < 4.0 + 0.3 - 0.05)
    assert not inside_wall.any()  # the disk (radius 0.3) never overlaps the wall
    assert np.linalg.norm(pos[0, -1] - [5, 0]) < 0.15  # reached and stopped at the last waypoint
    assert np.abs(pos[0, :, 1]).max() > 4.0  # it had to go round an end of the wall


def test_waypoints_in_order_and_arrival_time_respected():
    scene = _scene([{"id": "a", "position": [0, 0], "speed": 1.0,
                     "waypoints": [{"position": [3, 0]}, {"position": [3, 4], "time": 9.0}]}], duration=12.0)
    pos, _ = plan_orca(scene)
    d_first = np.linalg.norm(pos[0] - [3, 0], axis=1)
    d_last = np.linalg.norm(pos[0] - [3, 4], axis=1)
    assert d_first.min() < 0.45
    assert np.argmin(d_first) < np.argmax(d_last < 0.2)  # first waypoint visited before the second
    arrival = np.argmax(d_last < 0.3) * 0.1
    assert 8.0 <= arrival <= 9.6  # 7 m in 9 s: slower than its 1 m/s would be early (7 s)


def test_no_waypoints_walks_straight_along_heading():
    scene = _scene([{"id": "a", "position": [1, 2], "heading": np.pi / 2, "speed": 1.5}], duration=4.0)
    pos, head = plan_orca(scene)
    np.testing.assert_allclose(pos[0, -1], [1, 2 + 6.0], atol=0.05)
    np.testing.assert_allclose(head[0], np.pi / 2, atol=1e-6)


def test_two_agents_head_on_do_not_collide():
    scene = _scene([{"id": "a", "position": [-4, 0], "waypoints": [{"position": [4, 0]}]},
                    {"id": "b", "position": [4, 0.05], "waypoints": [{"position": [-4, 0]}]}], duration=12.0)
    pos, _ = plan_orca(scene)
    gap = np.linalg.norm(pos[0] - pos[1], axis=1)
    assert gap.min() > 0.6 - 0.02
    assert np.linalg.norm(pos[0, -1] - [4, 0]) < 0.2 and np.linalg.norm(pos[1, -1] - [-4, 0]) < 0.2


def test_stays_inside_walkable_area():
    walk = [[-3, -1], [6, -1], [6, 1], [-3, 1]]  # a 2 m wide corridor
    scene = _scene([{"id": "a", "position": [0, 0], "heading": 0.5, "speed": 1.5}], duration=5.0, walkable=[walk])
    pos, _ = plan_orca(scene)
    assert (np.abs(pos[0, :, 1]) <= 1.0 - 0.3 + 0.02).all() and (pos[0, :, 0] <= 6.0 - 0.3 + 0.02).all()


def test_replanned_every_two_seconds_it_continues_from_the_executed_state():
    scene = _scene([{"id": "a", "position": [-5, 0.3], "speed": 1.3,
                     "waypoints": [{"position": [0, 5]}, {"position": [5, 0], "time": 14.0}]},
                    {"id": "b", "position": [5, -5], "waypoints": [{"position": [-5, 5]}]}],
                   duration=16.0, obstacles=[{"polygon": WALL}])
    once, _ = plan_orca(scene)
    # planning the whole scene, the loop plans once and executes it all: the one-shot numbers
    np.testing.assert_allclose(loop.run(scene, OrcaPlanner(), PlanFollower()).plan_positions, once, atol=1e-5)
    done = loop.execute(scene, OrcaPlanner(horizon=5.2), PlanFollower())
    pos = done.state.positions
    np.testing.assert_allclose(pos[:, :21], once[:, :21], atol=1e-9)  # the first 2 s are the same simulation
    # each replan starts where the executed path ends, at its last velocity, heading for the first unreached
    # waypoint at the time left: it goes on as the one-shot simulation (starting at rest instead: 1 cm off)
    np.testing.assert_allclose(pos, once, atol=1e-3)
    assert done.state.next_waypoints() == [2, 1]
    assert 13.0 <= done.state.reached[0][1] <= 14.6  # the timed waypoint (14 s) on time


def test_ccw_orders_clockwise_polygons():
    assert ccw([(0, 0), (0, 1), (1, 1), (1, 0)]) == [(1, 0), (1, 1), (0, 1), (0, 0)]


def test_progress_and_cancel():
    scene = _scene([{"id": "a", "position": [0, 0]}], duration=3.0)
    seen = []
    plan_orca(scene, Progress(lambda f, m: seen.append(f)))
    assert seen and seen[-1] == 1.0 and seen == sorted(seen)
    with pytest.raises(Cancelled):
        plan_orca(scene, Progress(should_cancel=lambda: True))


def test_plot_scene_draws_a_png(tmp_path):
    from trace_pace_addon.plot import plot_scene

    scene = _scene([{"id": "a", "position": [-5, 0.3], "waypoints": [{"position": [5, 0]}]}], duration=2.0,
                   obstacles=[{"polygon": WALL}], walkable=[[[-8, -8], [8, -8], [8, 8], [-8, 8]]])
    pos, _ = plan_orca(scene)
    out = plot_scene(scene, pos, tmp_path / "p.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 5000
    with pytest.raises(ValueError):
        plot_scene(scene, pos[:, :, :1], tmp_path / "bad.png")


def test_orca_maps_scene_becomes_a_valid_crowd_scene(tmp_path):
    from trace_pace_addon.data.orca_gen import generate, load_scenes
    from trace_pace_addon.evaluation.orca import _maps_scene

    scenes = [s for p in generate("maps", 4, 0, tmp_path) for s in load_scenes(p)]
    for s in scenes:
        scene = _maps_scene(s)  # validation: no waypoint inside an obstacle, arrival times increasing
        assert len(scene.agents) == len(s["radii"]) and scene.duration == pytest.approx(10.0)
        for a, goals, times in zip(scene.agents, s["goals"], s["goal_times"]):
            n = int(np.isfinite(times).sum())
            kept = [int(np.argmin(np.linalg.norm(goals[:n] - w.position, axis=1))) for w in a.waypoints]
            assert kept == sorted(set(kept))  # generator goals, in order, none twice
            for k, w in zip(kept, a.waypoints):  # goal k is timed when goal k+1 was drawn; the last one is untimed
                assert (w.time is None) if k == n - 1 else w.time == pytest.approx(times[k + 1])
