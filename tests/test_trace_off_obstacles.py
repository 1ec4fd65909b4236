"""A chosen plan that passes too close to an obstacle is bent out of its way (`planner.off_obstacles`), and
the obstacle loss gives a way out of a box to plans deep inside it (`WalkableMap.outward`)."""
import numpy as np

from trace_pace_addon import maps
from trace_pace_addon.trace import guidance as G
from trace_pace_addon.trace import planner as P

BOX = np.array([[-1.2, 0.4], [-0.2, 0.4], [-0.2, 3.0], [-1.2, 3.0]])  # north of the line y = 0, its side 0.4 m off


def walkable(box=BOX):
    return G.WalkableMap(maps.WorldRaster.from_polygons([box], None, (-10, -10, 10, 10)))


def east(offset=0.0):
    t = np.arange(1, 41) * 0.1
    return np.stack([-2.0 + t, np.full_like(t, offset)], -1), np.zeros(40)  # 1 m/s along y = offset


def test_a_plan_passing_inside_its_disc_of_a_box_is_bent_out_and_back_onto_its_line():
    world = walkable()
    pos, head = east(0.2)  # 0.2 m from the box's side: inside a 0.55 m disc
    assert world.clearance(pos).min() < 0.3
    assert P.off_obstacles(pos, head, np.array([-2.0, 0.2]), 0.55, world, 0.1)
    assert world.clearance(pos).min() >= 0.55 - P.CLEAR_TOLERANCE
    assert pos[-1, 0] > 1.9 and abs(pos[-1, 1] - 0.2) < 0.1  # walked on past it, back near its line
    assert (pos[:, 1] <= 0.2 + 1e-9).all()  # bent away from the box (south), never towards it
    speeds = P.path_speeds(np.array([-2.0, 0.2]), pos, 0.1)
    assert speeds.max() < 1.6  # a step aside, not a jump


def test_a_clear_plan_and_one_through_a_box_too_deep_to_bend_are_left_as_they_are():
    world = walkable()
    clear, head = east(-1.0)
    assert not P.off_obstacles(clear, head, np.array([-2.0, -1.0]), 0.55, world, 0.1)
    np.testing.assert_array_equal(clear, east(-1.0)[0])
    big = walkable(np.array([[-1.0, -3.0], [3.0, -3.0], [3.0, 3.0], [-1.0, 3.0]]))  # the line runs 3 m inside it
    through, head = east(0.0)
    assert not P.off_obstacles(through, head, np.array([-2.0, 0.0]), 0.55, big, 0.1)
    np.testing.assert_array_equal(through, east(0.0)[0])


def test_outward_points_to_more_room_outside_and_inside_a_box():
    world = walkable()
    way = world.outward(np.array([[-0.7, 0.0], [-0.7, 0.8], [-0.7, 2.7]]))  # below, just inside the south side, near the north
    np.testing.assert_allclose(way[0], [0.0, -1.0], atol=0.1)  # to a pixel's precision
    np.testing.assert_allclose(way[1], [0.0, -1.0], atol=0.1)  # to a pixel's precision
    np.testing.assert_allclose(way[2], [0.0, 1.0], atol=0.1)  # to a pixel's precision


def test_a_plan_through_a_thin_wall_is_not_bent_but_stops_before_it():
    wall = walkable(np.array([[0.0, -3.0], [0.2, -3.0], [0.2, 3.0], [0.0, 3.0]]))  # a 0.2 m wall across x = 0.1
    pos, head = east(0.0)  # walks through it at step 20
    before = pos.copy()
    assert not P.off_obstacles(pos, head, np.array([-2.0, 0.0]), 0.3, wall, 0.1)
    np.testing.assert_array_equal(pos, before)
    assert not P.stop_short(pos, head, np.array([-2.0, 0.0]), 0.3, wall, 0.1, steps=15)  # beyond the steps asked
    assert P.stop_short(pos, head, np.array([-2.0, 0.0]), 0.3, wall, 0.1, steps=40)
    assert wall.signed_clearance(pos).min() >= 0.3 - P.CLEAR_TOLERANCE  # never into the wall
    assert np.abs(np.diff(pos[-10:], axis=0)).max() < 1e-9  # standing at the end
    assert pos[-1, 0] > -0.3  # it walked up to the wall first
    speeds = P.path_speeds(np.array([-2.0, 0.0]), pos, 0.1)
    assert np.abs(np.diff(speeds)).max() / 0.1 < 4.0  # comes to rest, no sudden stop


def test_an_agent_facing_a_box_turns_first_where_its_route_leads_round_it():
    from trace_pace_addon.scene import CrowdScene

    def turn(box_x: float) -> float:
        s = CrowdScene.from_dict({"version": 1, "duration": 10.0, "fps": 30, "agents": [
            {"id": "a", "position": [0.0, 0.0], "heading": 0.0, "speed": 1.4, "waypoints": [{"position": [box_x + 4.0, 0.0]}]}],
            "obstacles": [{"polygon": [[box_x, -2.0], [box_x + 2.0, -2.0], [box_x + 2.0, 1.0], [box_x, 1.0]], "height": 2.0}]})
        world = G.WalkableMap(maps.WorldRaster.from_scene(s))
        spots = P.stand_spots(s, world)[0]
        t = P.targets(s, P.Routes(s), spots, s.positions(), 0.0, [0], 52, 0.1, s.headings(),
                      lambda p: world.clearance(p) >= 0.3)
        return float(t.turn[0])

    # a box 1 m ahead, the route round its north corner (well over 45 degrees off): stop and turn first
    assert np.degrees(turn(1.0)) > 45
    # the same box 5 m ahead: the route leaves the heading by less, and nothing blocks the first 1.5 m
    assert turn(5.0) == 0.0


def test_a_plan_starting_against_a_wall_stands_rather_than_walking_into_it():
    wall = walkable(np.array([[0.0, -3.0], [0.4, -3.0], [0.4, 3.0], [0.0, 3.0]]))
    start = np.array([-0.2, 0.0])  # its disc already touching the wall, its centre 0.2 m out
    t = np.arange(1, 41) * 0.1
    pos, head = np.stack([start[0] + t, np.zeros_like(t)], -1), np.zeros(40)  # on east, into the wall at once
    assert P.stop_short(pos, head, start, 0.3, wall, 0.1, steps=20)
    np.testing.assert_allclose(pos, np.repeat(start[None], 40, 0))  # no clear step before it: it stands
    # a centre within STOP_SHORT_DEPTH of the wall counts as going in (the raster is a pixel off at best)
    skim, head = east(0.0)
    skim[:, 0] = np.minimum(skim[:, 0], -P.STOP_SHORT_DEPTH / 2)  # walks up to 0.05 m short of it, then along
    assert P.stop_short(skim, head, np.array([-2.0, 0.0]), 0.3, wall, 0.1, steps=40)
    assert wall.signed_clearance(skim).min() >= 0.3 - P.CLEAR_TOLERANCE


def test_a_plan_bent_off_a_box_still_stops_before_a_thin_wall_it_crosses(monkeypatch):
    wall = walkable(np.array([[0.6, -3.0], [0.8, -3.0], [0.8, 3.0], [0.6, 3.0]]))  # across the line at x = 0.7
    start = np.array([-2.0, 0.0])

    def bend_aside(pos, head, start, radius, walkable, dt):  # a bend that improves a graze, not the crossing
        pos[:, 1] -= 0.1
        return True

    monkeypatch.setattr(P, "off_obstacles", bend_aside)
    pos, head = east(0.0)
    assert P.keep_out(pos, head, start, 0.3, wall, 0.1, steps=40)
    assert wall.signed_clearance(pos).min() >= 0.3 - P.CLEAR_TOLERANCE  # stopped before the wall all the same
    assert pos[-1, 0] > 0.0  # after walking up to it
