"""CrowdResult version 2: planned vs executed paths, every plan, waypoints reached with their closest
approach, events as int codes with their names; version-1 files still load; the loop fills these in; the
per agent summary (waypoints, collisions, falls) and the CLI printing it."""
from pathlib import Path

import numpy as np
import pytest

from trace_pace_addon import loop, metrics
from trace_pace_addon.crowd_state import AgentEvent, Plan, Segment
from trace_pace_addon.orca import OrcaPlanner
from trace_pace_addon.plan_follower import PlanFollower
from trace_pace_addon.result import (EVENT_KINDS, RESULT_VERSION, CrowdResult, Events, Plans, ResultError,
                                     Waypoints)
from trace_pace_addon.result_summary import (agent_contacts, agent_outcomes, obstacle_contacts, polygon_distance,
                                             summary_lines)
from trace_pace_addon.scene import CrowdScene

V1_FILE = Path(__file__).parent / "data" / "result_v1.npz"  # written by result.py at fac394b (version 1)


def full_result(n=2, t=6):
    rng = np.random.default_rng(3)
    pos = rng.normal(size=(n, t, 2))
    return CrowdResult(
        agent_ids=[f"a{i}" for i in range(n)], plan_dt=0.1, plan_positions=pos, plan_headings=rng.normal(size=(n, t)),
        planned_positions=pos + 0.5, planned_headings=np.zeros((n, t)), planner="trace", seed=2,
        extras={"physics_fell": np.array([0, 1])},
        waypoints=Waypoints(agent=[0, 0, 1], positions=[[1, 2], [3, 4], [5, 6]], target_times=[np.nan, 4.0, np.nan],
                            reached_times=[0.3, np.nan, 0.5], closest=[0.2, 1.5, 0.4]),
        events=Events.from_list([AgentEvent(1, "fell", 0.4, (1.0, 2.0)), AgentEvent(0, "slipped", 0.2, (0.0, 0.5, 0.9)),
                                 AgentEvent(1, "hit_agent", 0.1, (3.0, 3.0))]),
        plans=Plans.stack([0.0, 0.2], [rng.normal(size=(n, 5, 2)), rng.normal(size=(n, 3, 2))],
                          [rng.normal(size=(n, 5)), rng.normal(size=(n, 3))]))


def test_round_trip_keeps_every_part_as_plain_arrays(tmp_path):
    r = full_result()
    path = r.save(tmp_path / "r.npz")
    with np.load(path, allow_pickle=False) as z:
        assert int(z["version"]) == RESULT_VERSION == 3
        assert z["event_kind"].dtype.kind == "i" and z["waypoint_reached_times"].dtype.kind == "f"
        assert list(z["event_kind_names"]) == list(EVENT_KINDS) + ["slipped"]  # unknown kinds get later codes
        assert z["plans_positions"].shape == (2, 2, 5, 2)
    again = CrowdResult.load(path)
    np.testing.assert_array_equal(again.planned_positions, r.planned_positions)
    assert np.abs(again.planned_positions - again.plan_positions - 0.5).max() < 1e-6
    np.testing.assert_array_equal(again.plan_positions, r.plan_positions)
    w = again.waypoints
    np.testing.assert_array_equal(w.agent, [0, 0, 1])
    np.testing.assert_array_equal(w.reached_times, [0.3, np.nan, 0.5])
    np.testing.assert_array_equal(w.target_times, [np.nan, 4.0, np.nan])
    np.testing.assert_array_equal(w.closest, [0.2, 1.5, 0.4])
    assert list(w.of(0)) == [0, 1] and list(w.reached) == [True, False, True]
    e = again.events
    assert e.names() == ["fell", "slipped", "hit_agent"] and list(e.kind) == [0, 4, 3]
    np.testing.assert_array_equal(e.position, [[1, 2], [0, 0.5], [3, 3]])  # a 3-D position keeps x, y
    assert list(e.of(1, "fell")) == [0] and list(e.of(0, "fell")) == [] and list(e.of(1)) == [0, 2]
    p = again.plans
    np.testing.assert_array_equal(p.steps, [5, 3])
    np.testing.assert_allclose(p.positions[1, :, :3], r.plans.positions[1, :, :3])
    assert np.isnan(p.positions[1, :, 3:]).all()  # padding after a shorter plan
    np.testing.assert_array_equal(again.extras["physics_fell"], [0, 1])
    assert again.version == 3


def test_a_version_1_file_still_loads_without_the_new_parts():
    r = CrowdResult.load(V1_FILE)
    rng = np.random.default_rng(1)  # the arrays it was written with, in order
    np.testing.assert_array_equal(r.plan_positions, rng.normal(size=(2, 6, 2)).astype(np.float32))
    np.testing.assert_array_equal(r.plan_headings, rng.normal(size=(2, 6)).astype(np.float32))
    np.testing.assert_array_equal(r.motion["root_positions"], rng.normal(size=(2, 4, 3)))
    assert r.version == 1 and r.agent_ids == ["p", "q"] and r.planner == "orca" and r.seed == 3
    assert r.waypoints is None and r.events is None and r.plans is None and r.planned_positions is None
    np.testing.assert_array_equal(r.executed_positions, r.plan_positions)
    # its bake extra (rest joints only, no body mesh) becomes the bodies; other extras stay extras
    assert r.bodies.rest_joints.shape == (2, 24, 3) and not r.bodies.has_mesh
    assert set(r.extras) == {"trace_chosen_sample"}


def test_an_unknown_version_and_a_partial_part_are_refused_by_name(tmp_path):
    path = full_result().save(tmp_path / "r.npz")
    with np.load(path) as z:
        arrays = dict(z)
    np.savez(tmp_path / "v9.npz", **{**arrays, "version": np.int64(9)})
    with pytest.raises(ResultError, match="version: unknown result version 9"):
        CrowdResult.load(tmp_path / "v9.npz")
    np.savez(tmp_path / "part.npz", **{k: v for k, v in arrays.items() if k != "waypoint_closest"})
    with pytest.raises(ResultError, match="^waypoint_closest: missing"):
        CrowdResult.load(tmp_path / "part.npz")
    np.savez(tmp_path / "names.npz", **{k: v for k, v in arrays.items() if k != "event_kind_names"})
    with pytest.raises(ResultError, match="^event_kind_names: missing"):
        CrowdResult.load(tmp_path / "names.npz")


@pytest.mark.parametrize("change, key", [
    (lambda r: setattr(r, "planned_positions", np.zeros((2, 5, 2))), "planned_positions"),
    (lambda r: setattr(r, "planned_headings", None), "planned_headings"),
    (lambda r: setattr(r.waypoints, "reached_times", np.zeros(2)), "waypoint_reached_times"),
    (lambda r: setattr(r.waypoints, "agent", np.array([0, 0, 2])), "waypoint_agent"),
    (lambda r: setattr(r.waypoints, "agent", np.array([1, 0, 0])), "waypoint_agent"),
    (lambda r: setattr(r.waypoints, "closest", np.array([0.1, np.nan, 0.2])), "waypoint_closest"),
    (lambda r: setattr(r.waypoints, "positions", np.zeros((3, 3))), "waypoint_positions"),
    (lambda r: setattr(r.events, "kind", np.array([0, 9, 1])), "event_kind"),
    (lambda r: setattr(r.events, "agent", np.array([0, 5, 1])), "event_agent"),
    (lambda r: setattr(r.events, "time", np.array([0.1, np.inf, 0.2])), "event_time"),
    (lambda r: setattr(r.events, "kinds", ("lost", "fell", "hit_obstacle", "hit_agent", "slipped")), "event_kind_names"),
    (lambda r: setattr(r.plans, "steps", np.array([5, 6])), "plans_steps"),
    (lambda r: r.plans.positions.__setitem__((1, 0, 1, 0), np.nan), "plans_positions"),
    (lambda r: setattr(r.plans, "headings", np.zeros((2, 2, 4))), "plans_headings"),
    (lambda r: setattr(r, "events", [("fell", 0.1)]), "events"),
])
def test_validation_names_the_bad_key(change, key):
    r = full_result()
    r.validate()
    change(r)
    with pytest.raises(ResultError, match=f"^{key}"):
        r.validate()


def test_nan_padding_is_allowed_only_after_a_plans_steps():
    r = full_result()
    r.plans.positions[1, :, 3:] = np.nan  # already the padding: fine
    r.validate()
    r.plans.steps[1] = 4
    with pytest.raises(ResultError, match="^plans_positions"):
        r.validate()


# ---------------------------------------------------------------- the loop fills the record in


class StraightPlanner:
    """Everyone walks on along their current heading at 1 m/s for `horizon` steps."""
    name = "straight"

    def __init__(self, horizon=30):
        self.horizon = horizon

    def plan(self, state, progress=None):
        h = state.headings[:, -1]
        ahead = np.arange(1, self.horizon + 1)[None, :, None] * state.dt * np.stack([np.cos(h), np.sin(h)], -1)[:, None]
        return Plan(positions=state.positions[:, -1:] + ahead, headings=np.repeat(h[:, None], self.horizon, 1))


class HalfStep:
    """Covers half of what each plan asks and reports a fall of agent 1 one second into its second segment."""
    progress_share = 0.0

    def follow(self, plan, state, seconds, progress=None):
        k = int(round(seconds / plan.dt))
        start = state.positions[:, -1:]
        calls = (state.follower_state or 0) + 1
        events = [AgentEvent(1, "fell", state.time + 1.0, (0.0, 5.0))] if calls == 2 else []
        return Segment(positions=start + 0.5 * (plan.positions[:, :k] - start), headings=plan.headings[:, :k],
                       speeds=np.full((len(start), k), 0.5), events=events, follower_state=calls)


def walkers(duration=7.0, waypoints=((2.55, 0), (20, 0))):
    return CrowdScene.from_dict({"version": 1, "duration": duration, "agents": [
        {"id": "a", "position": [0, 0], "heading": 0.0,
         "waypoints": [{"position": list(w), "time": min(6.0, duration) if k else None} for k, w in enumerate(waypoints)]},
        {"id": "b", "position": [0, 5], "heading": np.pi / 2}]})


def test_the_loop_records_reached_times_closest_approach_and_the_open_loop_plans():
    r = loop.run(walkers(), StraightPlanner(), PlanFollower())
    w = r.waypoints
    np.testing.assert_array_equal(w.agent, [0, 0])
    # 1 m/s along x: (2.55, 0) is within 0.5 m from x = 2.1 (t = 2.1 s); (20, 0) is 13 m off at the end (x = 7)
    np.testing.assert_allclose(w.reached_times, [2.1, np.nan])
    np.testing.assert_allclose(w.closest, [0.05, 13.0], atol=1e-6)
    np.testing.assert_array_equal(w.target_times, [np.nan, 6.0])  # the scene's time for it, NaN untimed
    # the open loop executes the plans: planned == executed; plans at 0, 2, 4 s in full (30 steps each)
    np.testing.assert_array_equal(r.planned_positions, r.plan_positions)
    np.testing.assert_allclose(r.plans.start_times, [0, 2, 4])
    np.testing.assert_array_equal(r.plans.steps, [30, 30, 30])
    np.testing.assert_allclose(r.plans.positions[1, 0, -1], [5.0, 0.0], atol=1e-6)  # from x = 2, 3 s ahead
    assert len(r.events) == 0 and r.events.kinds == EVENT_KINDS


def test_planned_and_executed_part_when_the_body_does_not_follow_exactly(tmp_path):
    r = loop.run(walkers(), StraightPlanner(), HalfStep())
    # executed: half of each plan (1 m per 2 s segment, 1.5 m in the last 3 s); planned: each plan's frames
    np.testing.assert_allclose(r.plan_positions[0, [20, 40, 70], 0], [1.0, 2.0, 3.5], atol=1e-6)
    np.testing.assert_allclose(r.planned_positions[0, [20, 21, 40, 41, 70], 0], [2.0, 1.1, 3.0, 2.1, 5.0], atol=1e-6)
    np.testing.assert_allclose(r.plans.positions[1, 0, 0], [1.1, 0.0], atol=1e-6)  # the 2nd plan starts from x = 1
    # at half speed (2.55, 0) is reached at x = 2.05, t = 4.1 s; the closest to (20, 0) is from x = 3.5
    np.testing.assert_allclose(r.waypoints.reached_times, [4.1, np.nan], atol=1e-9)
    np.testing.assert_allclose(r.waypoints.closest[1], 16.5, atol=1e-6)
    assert r.events.names() == ["fell"] and list(r.events.agent) == [1]
    np.testing.assert_allclose(r.events.time, [3.0])
    again = CrowdResult.load(r.save(tmp_path / "r.npz"))
    np.testing.assert_allclose(again.planned_positions, r.planned_positions)
    assert again.events.names() == ["fell"]
    outcome = agent_outcomes(again, walkers())
    assert outcome[1].falls == [(pytest.approx(3.0), (0.0, 5.0))] and outcome[0].falls == []


def test_a_waypoint_counts_only_after_the_one_before_it():
    # one 4 s segment along x: (1, 0) is passed at t = 0.5-1.5 s, but only becomes the next waypoint once
    # (3, 0) is reached (t = 2.5 s), after which the path moves away from it
    r = loop.run(walkers(4.0, ((3, 0), (1, 0))), StraightPlanner(horizon=40), PlanFollower(), replan_every=4.0)
    np.testing.assert_allclose(r.waypoints.reached_times, [2.5, np.nan])
    np.testing.assert_allclose(r.waypoints.closest, [0.0, 1.5], atol=1e-6)


def test_orca_walks_straight_through_one_waypoint_and_misses_the_one_out_of_reach():
    scene = CrowdScene.from_dict({"version": 1, "duration": 5.0, "agents": [
        {"id": "a", "position": [0, 0], "heading": 0.0, "speed": 1.2,
         "waypoints": [{"position": [3, 0]}, {"position": [40, 0]}]}]})
    r = loop.run(scene, OrcaPlanner(), PlanFollower())
    path = r.plan_positions[0].astype(np.float64)
    assert np.abs(path[:, 1]).max() < 1e-3 and np.all(np.diff(path[:, 0]) >= -1e-6)  # straight along +x
    first = int(np.flatnonzero(np.linalg.norm(path - [3, 0], axis=-1) <= 0.5)[0])
    assert 5 <= first <= 40  # reached while walking, not at the start
    np.testing.assert_allclose(r.waypoints.reached_times[0], first * 0.1, atol=1e-9)
    assert np.isnan(r.waypoints.reached_times[1])
    assert r.waypoints.closest[0] <= 0.5
    np.testing.assert_allclose(r.waypoints.closest[1], 40 - path[-1, 0], atol=1e-4)
    assert 30 < r.waypoints.closest[1] < 37  # 5 s of walking covers 3..10 m
    lines = summary_lines(r, scene)
    assert lines[0].startswith("outcome (executed paths): 1 of 2 waypoints reached")
    assert f"#1 {first * 0.1:.1f} s" in lines[1] and f"missed #2 (40.0, 0.0) by {40 - path[-1, 0]:.2f} m" in lines[1]


# ---------------------------------------------------------------- collisions and the summary


def test_agent_contacts_count_runs_of_overlap_as_metrics_counts_agents():
    t = np.arange(30) * 0.1
    pos = np.zeros((3, 30, 2))
    pos[0, :, 0] = t  # a walks along x
    pos[1, :, 0] = 3.0 - t  # b towards it: 0.6 m apart (two 0.3 m radii) from t = 1.2 until 1.8
    pos[1, :, 1] = 0.0
    pos[2] = [10.0, 10.0]
    contacts = agent_contacts(pos, [0.3, 0.3, 0.3], 0.1, ["a", "b", "c"])
    assert [c.other for c in contacts[0]] == ["b"] and [c.other for c in contacts[1]] == ["a"] and contacts[2] == []
    gap = np.abs(pos[0, :, 0] - pos[1, :, 0])
    inside = np.flatnonzero(gap < 0.6)
    assert contacts[0][0].start == pytest.approx(inside[0] * 0.1) and contacts[0][0].end == pytest.approx(inside[-1] * 0.1)
    collided = np.array([bool(c) for c in contacts])
    assert collided.mean() == pytest.approx(metrics.agent_collision_rate(pos, 0.3))
    # two separate meetings are two collisions
    pos2 = pos.copy()
    pos2[1, 15:] = [50.0, 0.0]
    pos2[1, 25:] = pos2[0, 25:]
    assert len(agent_contacts(pos2, 0.3, 0.1, ["a", "b", "c"])[0]) == 2


def test_polygon_distance_and_obstacle_contacts():
    square = [(0, 0), (2, 0), (2, 2), (0, 2)]
    d = polygon_distance(np.array([[1, 1], [3, 1], [3, 3], [1, -0.5], [0, 1]]), square)
    np.testing.assert_allclose(d, [0, 1, np.sqrt(2), 0.5, 0], atol=1e-12)
    pos = np.zeros((2, 10, 2))
    pos[0, :, 0] = -1.0 + 0.125 * np.arange(10)  # towards the square's left side: closer than 0.25 m from frame 7
    pos[1] = [5.0, 5.0]
    contacts = obstacle_contacts(pos, 0.25, 0.1, [square])
    assert [(c.other, c.start, c.end) for c in contacts[0]] == [("obstacle 0", pytest.approx(0.7), pytest.approx(0.9))]
    assert contacts[1] == []


def test_summary_lines_per_agent():
    scene = CrowdScene.from_dict({"version": 1, "duration": 2.0, "agents": [
        {"id": "a", "position": [0, 0], "heading": 0.0, "waypoints": [{"position": [1, 0], "time": 1.5},
                                                                     {"position": [9, 0]}]},
        {"id": "b", "position": [2.4, 0.0], "heading": np.pi},
        {"id": "c", "position": [0, 5], "heading": 0.0}],
        "obstacles": [{"polygon": [[0.5, 4], [1.5, 4], [1.5, 4.8], [0.5, 4.8]]}]})

    class Follower(HalfStep):
        def follow(self, plan, state, seconds, progress=None):
            seg = PlanFollower().follow(plan, state, seconds)
            seg.events = [AgentEvent(2, "fell", 1.2, (1.2, 5.0)), AgentEvent(2, "lost", 1.5, (1.5, 5.0))]
            return seg

    r = loop.run(scene, StraightPlanner(horizon=20), Follower())
    lines = summary_lines(r, scene)
    assert lines[0] == ("outcome (executed paths): 1 of 2 waypoints reached; 2 of 3 agents collided with an agent, "
                        "1 with an obstacle; 1 fell")
    # a: (1, 0) within 0.5 m from t = 0.5 s, but a timed waypoint (due 1.5 s) counts from 0.5 s before its
    # time, so at 1.0 s; b comes at it: 2.4 - 2t < 0.6 m (two radii) from t = 1.0 s
    assert lines[1].startswith("  a: reached 1 of 2 waypoints (#1 1.0 s (due 1.5 s)); missed #2 (9.0, 0.0) by 7.00 m; "
                               "collisions 1 with agents (b at 1.0 s), 0 with obstacles; no falls")
    assert lines[2].startswith("  b: no waypoints; collisions 1 with agents (a at 1.0 s)")
    assert lines[3] == ("  c: no waypoints; collisions 0 with agents, 1 with obstacles (obstacle 0 at 0.3 s); "
                        "fell at 1.2 s; lost its path at 1.5 s")
    v1 = CrowdResult(agent_ids=r.agent_ids, plan_dt=0.1, plan_positions=r.plan_positions,
                     plan_headings=r.plan_headings)
    assert "waypoints not recorded" in summary_lines(v1, scene)[1]


def test_the_cli_prints_the_summary_after_plan(tmp_path, capsys):
    from trace_pace_addon.cli import main
    scene = walkers(5.0, ((3, 0), (40, 0)))
    scene.to_json(tmp_path / "s.json")
    assert main(["plan", str(tmp_path / "s.json"), "--out", str(tmp_path / "r.npz")]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("wrote ") and "(2 agents, 51 plan steps)" in out[0]
    r = CrowdResult.load(tmp_path / "r.npz")
    assert out[1:] == summary_lines(r, scene)
    assert out[1].startswith("outcome (executed paths): 1 of 2 waypoints reached")
    assert out[2].startswith(f"  a: reached 1 of 2 waypoints (#1 {r.waypoints.reached_times[0]:.1f} s)")
    assert "missed #2 (40.0, 0.0)" in out[2] and out[3].startswith("  b: no waypoints")


def test_the_progress_printer_lives_in_progress(capsys):
    import io

    from trace_pace_addon import cli, progress
    assert cli.TerminalProgress is progress.TerminalProgress  # the old import path still works
    stream = io.StringIO()
    printer = progress.TerminalProgress(stream)
    for f in (0.0, 0.05, 0.5, 1.0):
        printer(f, f"at {f}")
    lines = stream.getvalue().splitlines()  # not a terminal: a line per 10 %
    assert [line.split()[0] for line in lines] == ["0.0%", "50.0%", "100.0%"]
