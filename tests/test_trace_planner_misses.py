"""The TRACE planner's fixes for the authored benchmark's last misses (issue 12, docs/results/trace_authored.md):
stand spots near each agent's own waypoint, hurrying to finish a route within the scene, and stopping short
where easing a jam leaves two plans deep in each other."""
import numpy as np

from trace_pace_addon import loop, maps
from trace_pace_addon.crowd_state import Plan
from trace_pace_addon.plan_follower import PlanFollower
from trace_pace_addon.scene import CrowdScene
from trace_pace_addon.trace import planner as P


def scene(agents, **extra):
    return CrowdScene.from_dict({"version": 1, "duration": 20.0, "agents": agents, **extra})


def spots_of(s):
    return P.stand_spots(s, P.G.WalkableMap(maps.WorldRaster.from_scene(s)))


def test_two_final_waypoints_too_close_to_share_get_stand_spots_next_to_their_own():
    # the demo's east_0 / east_1: final waypoints 0.47 m apart (two bodies need 0.65 m); the packing round
    # their mean put one of them 0.86 m from its own waypoint
    own = np.array([[8.0, -2.40], [8.0, -2.87]])
    s = scene([{"id": "a", "position": [-8.0, -2.95], "waypoints": [{"position": own[0].tolist()}]},
               {"id": "b", "position": [-8.0, -1.88], "waypoints": [{"position": own[1].tolist()}]}])
    spots, cluster = spots_of(s)
    assert cluster[0] == cluster[1] >= 0
    assert np.linalg.norm(spots[0] - spots[1]) >= 0.65 - 1e-9
    assert np.linalg.norm(spots - own, axis=1).max() < 0.3


def test_agents_sharing_one_waypoint_keep_their_packing():
    s = scene([{"id": f"a{k}", "position": [-6.0, 2.0 * k], "waypoints": [{"position": [4.0, 0.0]}]} for k in range(4)])
    spots, _ = spots_of(s)
    gaps = np.linalg.norm(spots[:, None] - spots[None], axis=-1)[np.triu_indices(4, 1)]
    assert gaps.min() >= 0.65 - 1e-9
    assert np.linalg.norm(spots - [4.0, 0.0], axis=1).min() < 1e-9  # one stands on it, the rest round it
    assert np.linalg.norm(spots - [4.0, 0.0], axis=1).max() < 0.65 + 1e-6


def test_flows_converging_on_one_waypoint_stand_round_it_on_the_side_they_come_from():
    # the exit flows: three from the west, three from the south; the last from the south had a spot on the
    # west side, walked round the agents standing there and stopped 1 m short of the spot
    west = [{"id": f"w{k}", "position": [-6.0 - 1.5 * k, 1.0 - k], "waypoints": [{"position": [6.0, 0.0]}]} for k in range(3)]
    south = [{"id": f"s{k}", "position": [4.0 + k, -9.0 - 1.5 * k], "speed": 1.3, "waypoints": [{"position": [6.0, 0.0]}]}
             for k in range(3)]
    spots = spots_of(scene(west + south))[0]
    gaps = np.linalg.norm(spots[:, None] - spots[None], axis=-1)[np.triu_indices(6, 1)]
    assert gaps.min() >= 0.65 - 1e-9
    assert spots[2, 0] < 6.0 - 0.3 and spots[5, 1] < -0.3  # the last of each flow on its own side
    # one stream (all from the west) fills the spot from the far side, as before
    stream = spots_of(scene([{"id": f"w{k}", "position": [-6.0 - 1.5 * k, 0.0], "waypoints": [{"position": [6.0, 0.0]}]}
                             for k in range(4)]))[0]
    assert np.linalg.norm(stream[0] - [6.0, 0.0]) < 1e-9 and stream[1:, 0].max() > 6.0


def test_an_agent_that_would_arrive_after_the_scene_ends_hurries_where_a_little_is_enough():
    agents = [{"id": "slow", "position": [-8.0, 0.0], "speed": 1.16, "waypoints": [{"position": [8.0, 0.0]}]},
              {"id": "in_time", "position": [-8.0, 3.0], "speed": 1.46, "waypoints": [{"position": [8.0, 3.0]}]},
              {"id": "hopeless", "position": [-8.0, 6.0], "speed": 0.6, "waypoints": [{"position": [8.0, 6.0]}]}]
    s = CrowdScene.from_dict({"version": 1, "duration": 12.0, "agents": agents})
    spots = spots_of(s)[0]
    t = P.targets(s, P.Routes(s), spots, s.positions(), 0.0, [0, 0, 0], 52, 0.1)
    np.testing.assert_allclose(t.speed, [16.0 / (12.0 - P.END_MARGIN), 1.46, 0.6])
    assert t.speed[0] <= P.HURRY * 1.16
    assert not t.timed.any()  # still an untimed route (its group paces with it)


def test_a_pair_that_no_sample_pace_or_easing_parts_stops_short_of_the_other():
    steps = np.arange(1, 21)[:, None]
    east = np.concatenate([0.2 * steps, np.zeros((20, 1))], 1)  # walks through where the other starts
    west = np.concatenate([3.0 - 0.2 * steps, np.zeros((20, 1))], 1)
    positions = np.stack([east[None], west[None]])  # (2 agents, 1 sample, 20, 2)
    speeds = np.full((2, 1, 20), 2.0)
    headings = np.stack([np.zeros((1, 20)), np.full((1, 20), np.pi)])
    start = np.array([[0.0, 0.0], [3.0, 0.0]])
    P.separate(positions, np.zeros((2, 1)), np.array([0, 0]), np.array([0.3, 0.3]), start=start, speeds=speeds,
               headings=headings)
    gap = np.linalg.norm(positions[0, 0] - positions[1, 0], axis=-1)
    assert gap.min() >= 0.6 - P.HALT_OVERLAP - 1e-9
    for a in range(2):  # each walked up to its stop and stands from there (speed 0, heading held)
        path = positions[a, 0]
        stop = int(np.flatnonzero(speeds[a, 0] == 0)[0])
        assert stop > 0 and np.allclose(path[stop:], path[stop - 1])
        assert np.allclose(headings[a, 0, stop:], headings[a, 0, 0])


def test_overlaps_are_kept_out_of_every_step_the_loop_executes_the_last_plan_to_the_scene_end():
    assert P.executed_steps(16.0, 0.0, 0.1, 52) == P.SEPARATE_STEPS == round(2.0 / 0.1)
    assert P.executed_steps(16.0, 12.0, 0.1, 52) == 40  # the plan at 12 s of 16 runs to the end
    assert P.executed_steps(16.0, 10.7, 0.1, 52) == P.SEPARATE_STEPS  # 5.3 s left: more than the horizon

    class Recorder:  # standing plans of the horizon's length; what the planner expects the loop to execute
        name, expected = "rec", []

        def plan(self, state, progress=None):
            self.expected.append(P.executed_steps(state.scene.duration, state.time, 0.1, 52))
            return Plan(positions=np.repeat(state.positions[:, -1:], 52, 1), headings=np.zeros((1, 52)))

    done = loop.execute(scene([{"id": "a", "position": [0, 0]}], duration=16.0), Recorder(), PlanFollower(), 2.0)
    times = list(done.plans.start_times) + [done.state.time]
    assert Recorder.expected == [round((b - a) / 0.1) for a, b in zip(times, times[1:])] == [20] * 6 + [40]


def test_turning_round_from_a_backward_start_speed_stands_and_turns():
    import math
    from trace_pace_addon.trace.planner import turn_round
    pos = np.cumsum(np.tile([[0.1, 0.0]], (20, 1)), axis=0)
    head = np.zeros(20)
    start = np.zeros(2)
    turn_round(pos, head, start, heading=0.0, speed=-0.4, angle=math.pi, dt=0.1)  # crashed: negative repeat
    assert np.isfinite(pos).all() and np.allclose(pos[0], start)  # no braking run-out: it turns where it is
    assert head[-1] == np.float64(math.pi) and pos[-1][0] < 0  # then walks the sample turned round


def test_a_timed_final_waypoint_in_the_horizon_keeps_its_on_time_route():
    # the demo's north walkers: the at-time loss alone let the choice take samples that rushed at 3-4 m/s
    s = scene([{"id": "a", "position": [0.0, 0.0], "speed": 1.0, "waypoints": [{"position": [8.0, 0.0], "time": 4.5}]}])
    t = P.targets(s, P.Routes(s), spots_of(s)[0], s.positions(), 0.0, [0], 52, 0.1)
    assert t.walking[0] and t.step[0] == 44
    np.testing.assert_allclose(t.route[0, :, 0], np.minimum(8.0 * (np.array(P.ROUTE_STEPS) + 1) / 45, 8.0), atol=1e-9)
