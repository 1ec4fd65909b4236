"""Joint sample selection on hand-made plans: each agent gets its own best sample unless that sample
collides with another agent's choice, and the scene's total loss never rises above the scene-wide choice."""
import numpy as np
import pytest
import torch

from trace_pace_addon.trace import guidance as G
from trace_pace_addon.trace.joint_selection import choose_jointly, scene_total
from trace_pace_addon.trace.sampler import SamplerOptions, choose

T = 20


def straight(start, end):
    f = np.linspace(1, T, T)[:, None] / T
    return np.asarray(start, float) + f * (np.asarray(end, float) - np.asarray(start, float))


def make_plans(paths):
    """paths[agent][sample] = (start, end) -> Plans (N, S, T)."""
    pos = torch.tensor(np.array([[straight(*p) for p in agent] for agent in paths]), dtype=torch.float64)
    n, s = pos.shape[:2]
    return G.Plans(pos, torch.zeros(n, s, T, dtype=torch.float64), torch.ones(n, s, T, dtype=torch.float64),
                   pos[:, 0, 0], 0.1)


def objectives(goals, radii):
    goal = torch.tensor(goals, dtype=torch.float64)
    r = torch.tensor(radii, dtype=torch.float64)
    return [G.Objective("waypoint", 1.0, lambda p: G.waypoint_at_time(p.positions, goal, torch.full((len(goal),), T - 1))),
            G.Objective("agent_avoidance", 1.0, lambda p: G.agent_collision(p.positions, r, 0.0))]


def test_each_agent_takes_its_own_best_sample_when_nothing_collides():
    # agent 0 wants sample 0, agent 1 wants sample 1; they walk 10 m apart, so no index suits both
    plans = make_plans([[((0, 0), (2, 0)), ((0, 0), (0, 2))],
                        [((0, 10), (2, 10)), ((0, 10), (0, 12))]])
    objs = objectives([[2, 0], [0, 12]], [0.3, 0.3])
    losses = G.evaluate(objs, plans)
    start = choose(losses, 2, 2, True)
    assert start[0] == start[1]  # the reference's one index per scene
    chosen = choose_jointly(objs, plans, losses, ["agent_avoidance"], start)
    assert chosen.tolist() == [0, 1]
    assert scene_total(objs, plans, losses, ["agent_avoidance"], chosen) < scene_total(
        objs, plans, losses, ["agent_avoidance"], start)


def test_a_combination_that_collides_is_avoided():
    # both agents' preferred samples end on the same spot at the same time; their other samples stop
    # short, 2 m apart: the joint choice lets one of them give way instead of colliding
    plans = make_plans([[((0, 0), (2, 0)), ((0, 0), (1, 0))],
                        [((4, 0), (2, 0)), ((4, 0), (3, 0))]])
    objs = objectives([[2, 0], [2, 0]], [0.3, 0.3])
    losses = G.evaluate(objs, plans)
    chosen = choose_jointly(objs, plans, losses, ["agent_avoidance"], np.array([0, 0]))
    assert sorted(chosen.tolist()) == [0, 1]  # one keeps its path, the other stops short
    final = torch.stack([plans.positions[i, chosen[i], -1] for i in range(2)])
    assert torch.linalg.norm(final[0] - final[1]) > 0.6


def test_selection_option_is_checked():
    with pytest.raises(ValueError, match="selection"):
        SamplerOptions(selection="best").check()
