"""The replanning loop: today's open-loop numbers through it, what a follower executes becoming the state the
next plan starts from, plan extras, motion, events, follower state and progress."""
from pathlib import Path

import numpy as np
import pytest
import torch

from trace_pace_addon import loop, pipeline
from trace_pace_addon.crowd_state import AgentEvent, CrowdState, Plan, Segment
from trace_pace_addon.plan_follower import PlanFollower
from trace_pace_addon.progress import Cancelled, Progress
from trace_pace_addon.scene import CrowdScene

# ORCA's numbers, captured with one torch thread from the code before the loop existed (commit 1141cf3:
# `plan_orca` through `pipeline.plan`), keys "<scene>_orca_positions|headings|extra_<name>". TRACE has no such
# reference: its sample choice turns float rounding into different runs on different machines (the same
# commit gave the demo plans metres apart on two machines, docs/results/trace_authored.md), so TRACE is held
# to what does not depend on the machine: one seed gives one result, on any number of threads.
REFERENCE = Path(__file__).parent / "data" / "open_loop_reference.npz"


def small_scene():
    """Three plans (20 + 20 + 40 steps): a past, an untimed then a timed waypoint, a group, an obstacle."""
    return CrowdScene.from_dict({
        "version": 1, "duration": 8.0, "seed": 5,
        "agents": [
            {"id": "a", "position": [0, 0], "heading": 0.0, "speed": 1.2,
             "waypoints": [{"position": [4, 1]}, {"position": [6, 3], "time": 6.5}]},
            {"id": "b", "position": [2, 3], "heading": -1.5, "speed": 1.0,
             "past": [[2, 4.0 - 0.1 * k] for k in range(11)][:-1] + [[2, 3]]},
            {"id": "c", "position": [-2, -2], "heading": 0.5, "waypoints": [{"position": [1, -1]}]},
        ],
        "groups": [["a", "c"]],
        "obstacles": [{"polygon": [[4, -3], [6, -3], [6, -1], [4, -1]]}],
    })


@pytest.fixture
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.mark.parametrize("name", ["demo", "small"])
def test_open_loop_orca_planning_gives_the_numbers_from_before_the_loop(name, one_thread):
    scene = pipeline.default_scene() if name == "demo" else small_scene()
    result = pipeline.plan(scene, "orca")
    prefix = f"{name}_orca_"
    with np.load(REFERENCE) as ref:
        np.testing.assert_allclose(result.plan_positions, ref[prefix + "positions"], atol=1e-5)
        np.testing.assert_allclose(result.plan_headings, ref[prefix + "headings"], atol=1e-5)
        extras = {k[len(prefix + "extra_"):]: ref[k] for k in ref.files if k.startswith(prefix + "extra_")}
    assert sorted(result.extras) == sorted(extras)
    for key, expected in extras.items():
        np.testing.assert_allclose(result.extras[key], expected, rtol=1e-5, atol=1e-5, err_msg=key)


def test_open_loop_trace_planning_is_one_result_per_seed_on_any_number_of_threads():
    threads = torch.get_num_threads()
    options = {"samples": 4, "steps": 5}
    try:
        runs = []
        for n in (1, 2, 1):
            torch.set_num_threads(n)
            runs.append(pipeline.plan(small_scene(), "trace", planner_options=options))
    finally:
        torch.set_num_threads(threads)
    first = runs[0]
    assert len(first.extras["trace_chosen_sample"]) == 3  # 8 s = 20 + 20 + 40 steps, three plans
    for other in runs[1:]:
        np.testing.assert_array_equal(other.plan_positions, first.plan_positions)
        np.testing.assert_array_equal(other.plan_headings, first.plan_headings)
        assert sorted(other.extras) == sorted(first.extras)
        for key in first.extras:
            np.testing.assert_array_equal(other.extras[key], first.extras[key], err_msg=key)
    moved = pipeline.plan(CrowdScene.from_dict({**small_scene().to_dict(), "seed": 6}), "trace",
                          planner_options=options)
    assert np.abs(moved.plan_positions - first.plan_positions).max() > 1e-3  # the seed does matter


class StraightPlanner:
    """Everyone walks on along their current heading at 1 m/s for `horizon` steps; records what it saw."""
    name = "straight"

    def __init__(self, horizon: int = 30):
        self.horizon, self.seen = horizon, []

    def plan(self, state, progress=None):
        self.seen.append({"time": state.time, "at": state.positions[:, -1].copy(), "memory": state.planner_state,
                          "next": state.next_waypoints()})
        h = state.headings[:, -1]
        ahead = np.arange(1, self.horizon + 1)[None, :, None] * state.dt * np.stack([np.cos(h), np.sin(h)], -1)[:, None]
        extras = {"start_x": state.positions[:, -1, 0]}
        if len(self.seen) == 1:
            extras["first_only"] = np.ones(len(h))
        return Plan(positions=state.positions[:, -1:] + ahead, headings=np.repeat(h[:, None], self.horizon, 1),
                    extras=extras, planner_state=len(self.seen))


def two_walkers(duration=7.0):
    return CrowdScene.from_dict({"version": 1, "duration": duration, "agents": [
        {"id": "a", "position": [0, 0], "heading": 0.0, "waypoints": [{"position": [2.55, 0]}, {"position": [20, 0]}]},
        {"id": "b", "position": [0, 5], "heading": np.pi / 2}]})


def test_plans_are_executed_for_replan_every_seconds_and_the_last_to_the_end():
    planner = StraightPlanner(horizon=30)
    done = loop.execute(two_walkers(), planner, PlanFollower())
    # 7 s: plans at 0 s and 2 s are followed for 2 s, the one at 4 s reaches the end and is followed for 3 s
    assert [s["time"] for s in planner.seen] == pytest.approx([0.0, 2.0, 4.0])
    assert [s["memory"] for s in planner.seen] == [None, 1, 2]  # each plan's planner_state reaches the next
    state = done.state
    assert state.positions.shape == (2, 71, 2) and state.time == pytest.approx(7.0)
    np.testing.assert_allclose(state.positions[0, :, 0], 0.1 * np.arange(71), atol=1e-9)  # seamless
    np.testing.assert_allclose(state.speeds, [1.0, 1.0])  # from the steps, the plan has no speeds
    # the first waypoint (2.55, 0) is within 0.5 m from x = 2.1 on; the second is never reached
    assert state.reached[0] == [pytest.approx(2.1)] and state.reached[1] == []
    assert [s["next"] for s in planner.seen] == [[0, 0], [0, 0], [1, 0]]
    np.testing.assert_allclose(done.plan_extras["start_x"], [[0, 0], [2, 0], [4, 0]], atol=1e-9)
    np.testing.assert_array_equal(done.plan_extras["first_only"], [[1, 1], [0, 0], [0, 0]])  # zeros where missing

    planner = StraightPlanner(horizon=30)
    loop.execute(two_walkers(), planner, PlanFollower(), replan_every=3.0)
    assert [s["time"] for s in planner.seen] == pytest.approx([0.0, 3.0, 6.0])
    planner = StraightPlanner(horizon=10)  # shorter than replan_every: each plan is followed to its end
    assert loop.execute(two_walkers(), planner, PlanFollower()).state.steps == 70 and len(planner.seen) == 7


class SlowBody:
    """A follower whose body covers half of what each plan asks, reports one fall, and has motion at fps."""
    progress_share = 0.5

    def follow(self, plan, state, seconds, progress=None):
        k = int(round(seconds / plan.dt))
        start = state.positions[:, -1:]
        positions = start + 0.5 * (plan.positions[:, :k] - start)
        calls = (state.follower_state or 0) + 1
        n, fps = len(state.scene.agents), state.scene.fps
        frames = int(round(seconds * fps)) + (1 if state.steps == 0 else 0)
        motion = {"fps": float(fps), "joint_names": [f"j{i}" for i in range(24)], "body_shapes": np.zeros((n, 10)),
                  "root_positions": np.full((n, frames, 3), float(calls)),
                  "joint_quaternions": np.zeros((n, frames, 24, 4)), "joint_positions": np.zeros((n, frames, 24, 3))}
        events = [AgentEvent(agent=1, kind="fall", time=state.time + 1.0, position=(0.0, 5.0))] if calls == 2 else []
        speeds = np.full((n, k), 0.5)
        return Segment(positions=positions, headings=plan.headings[:, :k], speeds=speeds, motion=motion,
                       events=events, follower_state=calls)


def test_the_next_plan_starts_from_what_the_follower_executed():
    planner = StraightPlanner(horizon=30)
    seen = []
    result = loop.run(two_walkers(), planner, SlowBody(), progress=Progress(lambda f, m: seen.append(f)))
    # at half speed the second plan starts at x = 1 m, not at the 2 m the first plan reached
    np.testing.assert_allclose(planner.seen[1]["at"][0], [1.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(result.plan_positions[0, -1], [3.5, 0.0], atol=1e-6)  # 1 + 1 + 1.5 m
    assert result.planner == "straight" and result.plan_positions.shape == (2, 71, 2)
    # motion: 7 s at 30 fps plus the t = 0 frame, segment after segment; constants from the segments
    root = result.motion["root_positions"]
    assert root.shape == (2, 211, 3) and result.motion["body_shapes"].shape == (2, 10)
    np.testing.assert_array_equal(root[0, :, 0], [1.0] * 61 + [2.0] * 60 + [3.0] * 90)
    assert seen == sorted(seen) and seen[-1] == 1.0

    done = loop.execute(two_walkers(), StraightPlanner(), SlowBody())
    assert done.state.follower_state == 3
    assert done.state.events == [AgentEvent(agent=1, kind="fall", time=pytest.approx(3.0), position=(0.0, 5.0))]
    np.testing.assert_allclose(done.state.speeds, [0.5, 0.5])  # the follower's, not the plan's


def test_followers_that_break_the_contract_are_named():
    class Short(SlowBody):
        def follow(self, plan, state, seconds, progress=None):
            segment = super().follow(plan, state, seconds)
            return Segment(segment.positions[:, :-1], segment.headings[:, :-1], segment.speeds[:, :-1])

    with pytest.raises(ValueError, match="asked for 20 frames, executed 19"):
        loop.run(two_walkers(), StraightPlanner(), Short())
    with pytest.raises(ValueError, match="not within the plan"):
        start = CrowdState.start(two_walkers())
        PlanFollower().follow(StraightPlanner(horizon=5).plan(start), start, 2.0)


def test_cancel_stops_the_loop():
    with pytest.raises(Cancelled):
        loop.run(two_walkers(), StraightPlanner(), PlanFollower(), progress=Progress(should_cancel=lambda: True))
