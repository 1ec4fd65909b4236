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
            G.agent_avoidance(1.0, r, 0.0)]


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


def test_pair_terms_match_the_loss_and_give_the_same_choice_as_full_evaluation():
    g = torch.Generator().manual_seed(0)
    n, s = 7, 5
    pos = torch.randn(n, s, T, 2, generator=g, dtype=torch.float64).cumsum(2) * 0.3
    plans = G.Plans(pos, torch.zeros(n, s, T, dtype=torch.float64), torch.ones(n, s, T, dtype=torch.float64), pos[:, 0, 0], 0.1)
    radii = torch.full((n,), 0.4, dtype=torch.float64)
    paired = G.agent_avoidance(1.0, radii, 0.2)
    # every sample's pair terms against sample k of the others sum to agent_collision within index k
    k = 3
    fixed = pos[:, k]
    terms = paired.pairs(pos, fixed, torch.arange(n))
    np.testing.assert_allclose(terms[:, k].sum(-1), G.agent_collision(pos, radii, 0.2)[:, k], atol=1e-9)
    generic = G.Objective("agent_avoidance", 1.0, paired.loss)  # same loss, no pair terms
    goal = torch.zeros(n, 2, dtype=torch.float64)
    wp = G.Objective("waypoint", 1.0, lambda p: G.waypoint_at_time(p.positions, goal, torch.full((n,), T - 1)))
    losses = G.evaluate([wp, paired], plans)
    start = choose(losses, n, s, True)
    fast = choose_jointly([wp, paired], plans, losses, ["agent_avoidance"], start)
    slow = choose_jointly([wp, generic], plans, losses, ["agent_avoidance"], start)
    assert fast.tolist() == slow.tolist() and fast.tolist() != start.tolist()


def test_selection_option_is_checked():
    with pytest.raises(ValueError, match="selection"):
        SamplerOptions(selection="best").check()
