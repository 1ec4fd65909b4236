"""bench.authored_scores on tiny hand-made paths: each threshold counted on the right side."""
import math

import numpy as np
import pytest

from bench import authored_scores as A
from trace_pace_addon.scene import CrowdScene


def scene(agents, **extra):
    return CrowdScene.from_dict({"version": 1, "duration": 2.0, "agents": agents, **extra})


def walk(y: float, frames: int = 21) -> np.ndarray:
    """Along x from -2 to 2 at height y (frames at 0.1 s)."""
    return np.stack([np.linspace(-2, 2, frames), np.full(frames, y)], -1)


def test_a_waypoint_passed_at_0_4_m_counts_and_at_0_6_m_does_not():
    s = scene([{"id": "a", "position": [-2, 0], "waypoints": [{"position": [0, 0]}, {"position": [2, 0]}]}])
    near = A.score(s, (walk(0.4) + [0, 0])[None], 0.1)
    assert (near.intermediate, near.finals) == (1, 1)
    far = A.score(s, walk(0.6)[None], 0.1)
    assert (far.intermediate, far.finals, far.waypoints_total) == (0, 0, 2)
    assert math.isnan(far.arrive_mean)


def test_a_shared_final_spot_counts_within_1_m_and_a_lone_one_within_0_5_m():
    lone = scene([{"id": "a", "position": [-2, 0], "waypoints": [{"position": [2, 0.8]}]}])
    assert A.score(lone, walk(0.0)[None], 0.1).finals == 0
    shared = scene([{"id": "a", "position": [-2, 0], "waypoints": [{"position": [2, 0.7]}]},
                    {"id": "b", "position": [-2, 3], "waypoints": [{"position": [2, 0.8]}]}])
    paths = np.stack([walk(0.0), walk(3.0)])
    s = A.score(shared, paths, 0.1)
    assert s.finals == 1  # a (0.7 m off) counts, b (2.2 m off) does not
    assert s.arrive_mean == pytest.approx(1.7)  # a's first frame within 1 m: x = 1.4


def test_a_timed_waypoint_counts_only_where_the_agent_is_at_its_time():
    s = scene([{"id": "a", "position": [-2, 0], "waypoints": [{"position": [0, 0], "time": 1.0},
                                                              {"position": [2, 0]}]}])
    assert A.score(s, walk(0.0)[None], 0.1).timed == 1  # x = 0 at frame 10
    late = np.concatenate([np.tile([[-2.0, 0.0]], (5, 1)), walk(0.0)[:16]])  # the same walk 0.5 s later
    assert A.score(s, late[None], 0.1).timed == 0


def test_collisions_are_pairs_of_centres_closer_than_0_5_m():
    s = scene([{"id": "a", "position": [-2, 0]}, {"id": "b", "position": [-2, 0.7]}, {"id": "c", "position": [-2, 5]}])
    assert A.score(s, np.stack([walk(0.0), walk(0.4), walk(5.0)]), 0.1).collisions == 1
    assert A.score(s, np.stack([walk(0.0), walk(0.6), walk(5.0)]), 0.1).collisions == 0


def test_clearance_and_group_spread():
    s = scene([{"id": "a", "position": [-2, 0]}, {"id": "b", "position": [-2, 2]}], groups=[["a", "b"]],
              obstacles=[{"polygon": [[-1, -1.5], [1, -1.5], [1, -0.5], [-1, -0.5]]}])
    paths = np.stack([walk(0.0), walk(2.0)])
    out = A.score(s, paths, 0.1)
    assert out.clearance == pytest.approx(0.5 - 0.3) and out.obstacle_hits == 0
    assert out.group_spread == pytest.approx(2.0)
    paths[0, 10:, 1] = -0.6  # walks into the box
    hit = A.score(s, paths, 0.1)
    assert hit.obstacle_hits == 1 and hit.clearance == pytest.approx(-0.3)
    assert hit.group_spread == pytest.approx(2.6)  # the 90th percentile of 2.0 (10 frames) and 2.6 (11)


def test_end_distance_is_the_mean_over_agents_with_waypoints_of_last_position_to_final_waypoint():
    s = scene([{"id": "a", "position": [-2, 0], "waypoints": [{"position": [2, 0.4]}]},
               {"id": "b", "position": [-2, 2], "waypoints": [{"position": [1, 2]}]},
               {"id": "idle", "position": [0, 5]}])
    paths = np.stack([walk(0.0), walk(2.0), np.tile([0.0, 5.0], (21, 1))])
    assert A.score(s, paths, 0.1).end_mean == pytest.approx((0.4 + 1.0) / 2)
