"""The TRACE planner's route logic (issue 12): shared final spots, passed waypoints that advance, timed route
points and waits, turning round, routes round obstacles; and one closed-loop run with the bundled weights."""
import math

import numpy as np
import pytest
import torch

from trace_pace_addon import maps
from trace_pace_addon.crowd_state import CrowdState, Segment
from trace_pace_addon.pipeline import plan
from trace_pace_addon.scene import CrowdScene
from trace_pace_addon.trace import planner as P

ANY = lambda p: np.ones(len(p), bool)  # noqa: E731 (no obstacles: every point is clear)


def scene(agents, **extra):
    return CrowdScene.from_dict({"version": 1, "duration": 20.0, "agents": agents, **extra})


def aims(s, time, reached, start=None, headings=None, clearance=None):
    """The planner's targets; with `clearance`, obstacles count where a body of that radius cannot stand."""
    world = P.G.WalkableMap(maps.WorldRaster.from_scene(s))
    spots = P.stand_spots(s, world)[0]
    start = s.positions() if start is None else start
    clear = None if clearance is None else (lambda p: world.clearance(p) >= clearance)
    return P.targets(s, P.Routes(s), spots, start, time, reached, 52, 0.1, headings, clear)


def test_agents_sent_to_one_spot_get_stand_spots_around_it_apart_and_clear_of_obstacles():
    agents = [{"id": f"a{k}", "position": [-6.0, 2.0 * k], "waypoints": [{"position": [4.0, 0.1 * k]}]} for k in range(6)]
    agents.append({"id": "lone", "position": [-6, -4], "waypoints": [{"position": [0.0, -4.0]}]})
    s = scene(agents, obstacles=[{"polygon": [[4.9, -1], [6, -1], [6, 1], [4.9, 1]]}])
    spots, cluster = P.stand_spots(s, P.G.WalkableMap(maps.WorldRaster.from_scene(s)))
    shared = spots[:6]
    gaps = np.linalg.norm(shared[:, None] - shared[None], axis=-1)[np.triu_indices(6, 1)]
    assert gaps.min() >= 0.65 - 1e-9  # two radii and the margin: no one stands on another
    assert np.linalg.norm(shared - [4.0, 0.25], axis=1).max() < 1.0  # all within the 1 m of a shared spot
    assert (shared[:, 0] < 4.9 - 0.3 + 1e-6).all()  # none inside or touching the wall east of it
    np.testing.assert_allclose(spots[6], [0.0, -4.0])  # a spot of its own is its waypoint
    assert len(set(cluster[:6])) == 1 and cluster[0] >= 0 and cluster[6] == -1


def test_a_plan_passing_an_intermediate_waypoint_is_bent_through_it_and_the_route_moves_on():
    s = scene([{"id": "a", "position": [0, 0], "waypoints": [{"position": [3, 0.8]}, {"position": [8, 0]}]}])
    path = np.stack([0.12 * np.arange(1, 53), np.zeros(52)], -1)  # walks past it 0.8 m off
    head = np.zeros(52)
    P.edit_path(aims(s, 0.0, [0]), 0, np.zeros(2), 0.0, 1.2, path, head, 0.1, ANY)
    assert np.linalg.norm(path - [3, 0.8], axis=1).min() < 1e-6
    assert np.linalg.norm(path[0]) < 0.2 and np.linalg.norm(np.diff(path, axis=0), axis=1).max() < 0.25  # no jump
    np.testing.assert_allclose(path[-1], [0.12 * 52, 0.0])  # back on the sampled path after the bend
    state = CrowdState.start(s)
    state.advance(Segment(positions=path[None, :30], headings=head[None, :30], speeds=np.ones((1, 30))))
    assert state.next_waypoints() == [1]
    assert aims(s, 3.0, state.next_waypoints(), state.positions[:, -1]).goal[0].tolist() == [8, 0]
    # a miss that would need more than MAX_BEND sideways is left for the next plan
    late = np.stack([0.12 * np.arange(1, 53) + 2.6, np.zeros(52)], -1)
    before = late.copy()
    P.edit_path(aims(s, 0.0, [0], np.array([[2.6, 0.0]])), 0, np.array([2.6, 0.0]), 0.0, 1.2, late, head, 0.1, ANY)
    np.testing.assert_array_equal(late, before)


def test_a_timed_waypoint_beyond_the_horizon_sets_route_points_that_arrive_on_time():
    s = scene([{"id": "a", "position": [0, 0], "speed": 1.4,
                "waypoints": [{"position": [12, 0], "time": 12.0}, {"position": [15, 0]}]}])
    t = aims(s, 0.0, [0])
    assert t.timed[0] and not t.reach[0] and t.speed[0] == pytest.approx(1.0)  # 12 m in 12 s, not 1.4 m/s
    np.testing.assert_allclose(t.route[0, :, 0], (np.array(P.ROUTE_STEPS) + 1) * 0.1 * 1.0)
    names = {o.name for o in P.scene_objectives(s, maps.WorldRaster.from_scene(s), t, torch.Generator())}
    assert "timed_route" in names and "waypoint" not in names
    # in the horizon: the at-time step, and route points up to it that reach it at that step
    t = aims(s, 8.0, [0], np.array([[8.0, 0.0]]))
    assert t.step[0] == 39 and t.route[0, 3, 0] == pytest.approx(12.0)
    # a timed waypoint passed early is not reached yet: the agent must be there at its time
    state = CrowdState.start(s)
    walk = np.stack([0.2 * np.arange(1, 81), np.zeros(80)], -1)[None]  # at x = 12 at 6 s
    state.advance(Segment(positions=walk, headings=np.zeros((1, 80)), speeds=np.ones((1, 80))))
    assert state.next_waypoints() == [0]


def test_an_agent_early_at_a_timed_waypoint_waits_there_until_its_time():
    s = scene([{"id": "a", "position": [0, 0], "waypoints": [{"position": [0.5, 0], "time": 3.0},
                                                             {"position": [6, 0]}]}])
    t = aims(s, 0.0, [0])
    assert t.wait[0] == 29 and t.goal[0].tolist() == [6, 0]  # standing to 3 s, meanwhile aimed at the next one
    path = np.stack([0.12 * np.arange(1, 53), np.zeros(52)], -1)
    head = np.zeros(52)
    P.edit_path(t, 0, np.zeros(2), 0.0, 0.0, path, head, 0.1, ANY)
    np.testing.assert_allclose(path[25:30], [[0.5, 0.0]] * 5, atol=1e-9)  # there (settled at 0.4 m/s), standing to 3 s
    np.testing.assert_allclose(path[30], [0.5 + 0.12, 0.0])  # then the sample, from the waypoint


def test_an_agent_facing_away_stops_turns_round_and_walks_its_route():
    s = scene([{"id": "a", "position": [0, 0], "heading": 0.0, "waypoints": [{"position": [-8, 0]}]}])
    t = aims(s, 0.0, [0], headings=np.array([0.0]))
    assert abs(t.turn[0]) == pytest.approx(math.pi)
    path = np.stack([0.12 * np.arange(1, 53), np.zeros(52)], -1)  # the model's sample: on, away from the goal
    head = np.zeros(52)
    P.edit_path(t, 0, np.zeros(2), 0.0, 1.2, path, head, 0.1, ANY)
    assert path[:, 0].max() < 0.5  # brakes within 0.4 m
    assert path[-1, 0] < -3.0 and abs(math.remainder(head[-1] - math.pi, 2 * math.pi)) < 1e-6  # walking to it
    assert np.linalg.norm(np.diff(path, axis=0), axis=1).max() / 0.1 < 1.3  # no jump


def test_a_plan_cutting_a_corner_by_1_8_m_is_bent_through_its_waypoint():
    s = scene([{"id": "a", "position": [0, 0], "waypoints": [{"position": [3, 1.8]}, {"position": [3, 10]}]}])
    path = np.stack([0.12 * np.arange(1, 53), np.zeros(52)], -1)  # walks on 1.8 m short of the corner
    P.edit_path(aims(s, 0.0, [0]), 0, np.zeros(2), 0.0, 1.2, path, np.zeros(52), 0.1, ANY)
    assert np.linalg.norm(path - [3, 1.8], axis=1).min() < 1e-6
    far = np.stack([0.12 * np.arange(1, 53), np.full(52, -0.3)], -1)  # 2.1 m off: left to the next plans
    before = far.copy()
    P.edit_path(aims(s, 0.0, [0]), 0, np.zeros(2), 0.0, 1.2, far, np.zeros(52), 0.1, ANY)
    np.testing.assert_array_equal(far, before)


def test_an_agent_well_off_its_route_turns_first_and_one_facing_a_wall_turns_sooner():
    def turn(heading_deg: float, obstacles=()) -> float:
        """The turn (degrees) of an agent at the origin heading `heading_deg`, its goal 8 m east."""
        s = scene([{"id": "a", "position": [0, 0], "heading": 0.0, "waypoints": [{"position": [8.0, 0.0]}]}],
                  obstacles=list(obstacles))
        return math.degrees(aims(s, 0.0, [0], headings=np.radians([heading_deg]), clearance=0.3).turn[0])

    # pushed 70 degrees off its goal in a crowd, the model's samples walk on: it turns first (not at 50)
    assert turn(70.0) == pytest.approx(-70.0, abs=0.5)
    assert turn(50.0) == 0.0
    # 30 degrees off, facing a wall 0.9 m ahead that its route runs along: it turns first; in the open not
    wall = {"polygon": [[-8.0, 0.75], [12.0, 0.75], [12.0, 1.25], [-8.0, 1.25]]}
    assert turn(30.0, [wall]) == pytest.approx(-30.0, abs=0.5)
    assert turn(30.0) == 0.0
    assert turn(20.0, [wall]) == 0.0


def test_a_goal_behind_an_obstacle_is_routed_round_it():
    s = scene([{"id": "a", "position": [-5, 0], "waypoints": [{"position": [5, 0]}]}],
              obstacles=[{"polygon": [[-1, -2], [1, -2], [1, 2], [-1, 2]]}])
    line = P.Routes(s).leg((-5.0, 0.0), (5.0, 0.0))
    assert len(line) >= 2 and tuple(line[-1]) == (5.0, 0.0)
    assert (np.abs(line[:-1, 1]) >= 2.0 + 0.3).all()  # round the corners, a body's width off


def test_agents_sent_to_one_spot_gather_round_it_without_overlapping_with_the_bundled_weights():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        s = CrowdScene.from_dict({"version": 1, "duration": 8.0, "seed": 3, "agents": [
            {"id": f"a{k}", "position": [-3.0, -1.5 + 1.5 * k], "heading": 0.0, "waypoints": [{"position": [2.0, 0.0]}]}
            for k in range(3)]})
        ends = plan(s, "trace", planner_options={"samples": 6, "steps": 5}).plan_positions[:, -1]
    finally:
        torch.set_num_threads(threads)
    assert np.linalg.norm(ends - [2.0, 0.0], axis=1).max() < 1.0
    assert np.linalg.norm(ends[:, None] - ends[None], axis=-1)[np.triu_indices(3, 1)].min() > 0.6


def test_chosen_plans_that_still_overlap_are_separated_where_a_free_sample_exists():
    x = np.linspace(0, 2, 20)
    a = np.stack([x, np.zeros(20)], -1)
    positions = np.stack([np.stack([a, a + [0, 3]]), np.stack([a + [0, 0.3], a + [0, 1.0]])])  # (2 agents, 2 samples)
    losses = np.array([[0.0, 1.0], [0.0, 5.0]])  # the overlapping pair is each agent's best by its losses
    chosen = P.separate(positions, losses, np.array([0, 0]), np.array([0.3, 0.3]))
    assert chosen.tolist() == [0, 1]  # the later agent steps 1 m aside
    stuck = positions.copy()
    stuck[1, 1], stuck[0, 1] = a + [0, 0.2], a + [0, 0.1]  # neither has a free sample: the choice stays
    assert P.separate(stuck, losses, np.array([0, 0]), np.array([0.3, 0.3])).tolist() == [0, 0]
    # ... but where one of them has a sample that overlaps less, it takes that one (a jam eased)
    eased = stuck.copy()
    eased[1, 1] = a + [0, 0.5]
    assert P.separate(eased, losses, np.array([0, 0]), np.array([0.3, 0.3])).tolist() == [0, 1]
    # ... unless one of them may yield: agent 1, crossing agent 0's path, waits 1 s (after 0.5 s it still
    # meets it), then walks its plan
    cross = np.stack([np.stack([a, a + [0, 0.1]]),
                      np.stack([np.stack([np.ones(20), -1.1 + 0.11 * np.arange(1, 21)], -1)] * 2)])
    walk = cross[1, 0].copy()
    speeds = np.full((2, 2, 20), 1.1)
    chosen = P.separate(cross, losses, np.array([0, 0]), np.array([0.3, 0.3]), start=np.array([[0.0, 0.0], [1.0, -1.1]]),
                        speeds=speeds)
    assert chosen.tolist() == [0, 0]
    np.testing.assert_allclose(cross[1, 0, :10], [[1.0, -1.1]] * 10)  # standing where it is for 10 steps
    np.testing.assert_allclose(cross[1, 0, 10:], walk[:10])  # then its plan
    np.testing.assert_allclose(speeds[1, 0], [0.0] * 10 + [1.1] * 10)
    assert np.linalg.norm(cross[0, 0] - cross[1, 0], axis=-1).min() >= 0.6


def test_a_route_that_turns_back_at_a_waypoint_waits_there_for_the_turn():
    # 1.45 m short of a corner, the next waypoint 10 m back the way it came: the route's later points
    # stay at the corner for the stop and the turn (they ran back from it at once, and the choice took
    # samples that turned back short of it)
    s = scene([{"id": "a", "position": [9.6, 3.6], "heading": math.pi / 2, "speed": 1.4,
                "waypoints": [{"position": [10.0, 5.0]}, {"position": [10.0, -5.0]}]}])
    t = aims(s, 0.0, [0], headings=np.array([math.pi / 2]))
    gap = math.hypot(0.4, 1.4)
    angle = math.pi - math.atan2(0.4, 1.4)  # the way in, then straight back south
    delay = angle / P.TURN_RATE + 2 * 1.4 / P.STOP_DECELERATION
    ahead = (np.asarray(P.ROUTE_STEPS) + 1) * 0.1 * 1.4
    expected = np.where(ahead > gap, np.maximum(gap, ahead - delay * 1.4), ahead)
    back = lambda p: abs(p[0] - 10.0) < 1e-9 and p[1] < 5.0 - 1e-9  # on the leg south from the corner
    along_route = lambda p: gap + 5.0 - p[1] if back(p) else float(np.linalg.norm(p - [9.6, 3.6]))
    np.testing.assert_allclose([along_route(p) for p in t.route[0]], expected, atol=1e-6)
    assert np.linalg.norm(t.route[0, 1] - [10.0, 5.0]) < 1e-6  # at 2 s still at the corner
    # a corner turned by 90 degrees costs no delay
    s = scene([{"id": "a", "position": [8.0, 5.0], "heading": 0.0, "speed": 1.4,
                "waypoints": [{"position": [10.0, 5.0]}, {"position": [10.0, -5.0]}]}])
    t = aims(s, 0.0, [0], headings=np.array([0.0]))
    np.testing.assert_allclose(t.route[0, 1], [10.0, 5.0 - (2.0 * 1.4 - 2.0)], atol=1e-6)


def test_an_agent_short_of_a_corner_it_must_turn_back_at_reaches_it_then_walks_back_with_the_bundled_weights():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        s = CrowdScene.from_dict({"version": 1, "duration": 14.0, "seed": 0, "agents": [
            {"id": "a", "position": [9.6, 3.6], "heading": math.pi / 2, "speed": 1.4,
             "waypoints": [{"position": [10.0, 5.0]}, {"position": [10.0, -5.0]}]}]})
        pos = plan(s, "trace").plan_positions[0]
    finally:
        torch.set_num_threads(threads)
    assert np.linalg.norm(pos - [10.0, 5.0], axis=1).min() < 0.5  # it hovered 1.0-1.4 m short for the whole scene
    assert np.linalg.norm(pos[-1] - [10.0, -5.0]) < 0.5
