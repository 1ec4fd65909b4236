"""Each TRACE guidance loss on hand-made trajectories: (near) zero when satisfied, and a descent step
along its gradient moves the trajectory toward satisfying it."""
import numpy as np
import pytest
import torch

from trace_pace_addon import maps
from trace_pace_addon.trace import guidance as G
from trace_pace_addon.trace.sampler import choose

T = 10
DT = 0.1


def line(start, end, n=T):
    """(1, 1, n, 2) straight trajectory from start to end (excluding start)."""
    s, e = np.asarray(start, float), np.asarray(end, float)
    f = np.linspace(1, n, n)[:, None] / n
    return torch.tensor((s + f * (e - s))[None, None], dtype=torch.float64, requires_grad=True)


def descend(loss_fn, pos, lr=1e-2):
    loss = loss_fn(pos).sum()
    grad, = torch.autograd.grad(loss, pos)
    return (pos - lr * grad).detach(), loss.item(), grad


def test_waypoint_any_time_small_when_passing_the_goal_and_pulls_toward_it():
    goal = torch.tensor([[2.0, 0.0]], dtype=torch.float64)
    through = line([0, 0], [4, 0])
    missing = line([0, 1], [4, 1])
    # softmin weights at a 1 m temperature keep some weight on nearby steps, so "satisfied" is "much lower"
    assert G.waypoint_any_time(through, goal).item() < 0.5 * G.waypoint_any_time(missing, goal).item()
    moved, before, _ = descend(lambda p: G.waypoint_any_time(p, goal), missing, lr=1.0)
    assert G.waypoint_any_time(moved, goal).item() < before
    closest = int(torch.linalg.norm(missing[0, 0] - goal, dim=-1).argmin())
    assert moved[0, 0, closest, 1] < 1.0  # the nearest point moved toward y = 0


def test_waypoint_at_time_zero_on_time_and_gradient_only_at_that_step():
    goal = torch.tensor([[1.0, 0.0]], dtype=torch.float64)
    pos = line([0, 0], [2, 0])  # step index 4 is at x = 1.0
    assert G.waypoint_at_time(pos, goal, torch.tensor([4])).item() == pytest.approx(0, abs=1e-5)
    loss = G.waypoint_at_time(pos, torch.tensor([[1.0, 1.0]], dtype=torch.float64), torch.tensor([4])).sum()
    grad, = torch.autograd.grad(loss, pos)
    assert grad[0, 0, 4, 1] < 0 and grad[0, 0, 4, 0] == pytest.approx(0, abs=1e-9)  # descent raises y
    assert torch.count_nonzero(grad[0, 0, :4]) == 0 and torch.count_nonzero(grad[0, 0, 5:]) == 0


def test_global_waypoint_progress_hinge():
    start = torch.zeros(1, 2, dtype=torch.float64)
    goal = torch.tensor([[20.0, 0.0]], dtype=torch.float64)
    v = torch.tensor([1.0], dtype=torch.float64)  # reach T*dt*v = 1 m < 20 m: hinge regime
    fast = line([0, 0], [1.0, 0])  # progress 1.0 >= max(0.7 * 1, 0.5)
    assert G.global_waypoint(fast, start, goal, v, DT).item() == 0
    slow = line([0, 0], [0.2, 0])
    moved, before, _ = descend(lambda p: G.global_waypoint(p, start, goal, v, DT), slow, lr=0.1)
    assert before > 0 and moved[0, 0, -1, 0] > slow[0, 0, -1, 0]
    near_goal = torch.tensor([[0.5, 0.0]], dtype=torch.float64)  # within reach: any-time loss instead
    assert G.global_waypoint(fast, start, near_goal, v, DT).item() == pytest.approx(
        G.waypoint_any_time(fast, near_goal).item())


def test_agent_collision_zero_apart_and_pushes_apart():
    radii = torch.tensor([0.3, 0.3], dtype=torch.float64)
    apart = torch.cat([line([0, 0], [1, 0]), line([0, 2], [1, 2])]).detach().requires_grad_(True)
    assert G.agent_collision(apart, radii, 0.2).sum().item() == 0
    close = torch.cat([line([0, 0], [1, 0]), line([0, 0.5], [1, 0.5])]).detach().requires_grad_(True)
    loss = G.agent_collision(close, radii, 0.2)
    assert (loss > 0).all()
    moved, _, _ = descend(lambda p: G.agent_collision(p, radii, 0.2), close, lr=0.01)
    gap = lambda p: (p[1, 0, :, 1] - p[0, 0, :, 1]).mean().item()
    assert gap(moved) > gap(close)
    assert G.agent_collision(close, radii, 0.0).sum() < G.agent_collision(close, radii, 0.2).sum()


def test_obstacle_collision_zero_on_walkable_and_pushes_off_the_obstacle():
    box = np.array([[1.0, -5.0], [5.0, -5.0], [5.0, 5.0], [1.0, 5.0]])  # obstacle occupies x in [1, 5]
    walkable = G.WalkableMap(maps.WorldRaster.from_polygons([box], None, (-10, -10, 10, 10)))
    size = torch.tensor([0.6], dtype=torch.float64)
    heading = torch.zeros(1, 1, T, dtype=torch.float64)
    free = line([-2, 0], [-1, 0])
    assert G.obstacle_collision(free, heading, size, size, walkable).item() == 0
    touching = (torch.zeros(1, 1, T, 2, dtype=torch.float64) + torch.tensor([0.9, 0.0], dtype=torch.float64)
                ).requires_grad_(True)  # footprint spans x in [0.6, 1.2]: partly off
    moved, before, _ = descend(lambda p: G.obstacle_collision(p, heading, size, size, walkable), touching, lr=1e-3)
    assert before > 0 and (moved[..., 0] < 0.9).all()


def test_obstacle_collision_costs_more_deep_inside_than_grazing_and_leads_out_by_the_nearest_side():
    box = np.array([[1.0, -5.0], [5.0, -5.0], [5.0, 5.0], [1.0, 5.0]])  # obstacle occupies x in [1, 5]
    walkable = G.WalkableMap(maps.WorldRaster.from_polygons([box], None, (-10, -10, 10, 10)))
    size = torch.tensor([0.6], dtype=torch.float64)
    heading = torch.zeros(1, 1, T, dtype=torch.float64)
    at = lambda x: (torch.zeros(1, 1, T, 2, dtype=torch.float64) + torch.tensor([x, 0.0], dtype=torch.float64)
                    ).requires_grad_(True)  # noqa: E731
    grazing = G.obstacle_collision(at(0.9), heading, size, size, walkable)
    just_in, deep = (G.obstacle_collision(at(x), heading, size, size, walkable) for x in (1.6, 2.5))
    assert (grazing < just_in).all() and (just_in < deep).all()  # wholly off: every point counts, and depth
    for x, out in ((1.6, -1.0), (4.2, 1.0)):  # nearer the west / east side: descent leads out that way
        p = at(x)
        grad, = torch.autograd.grad(G.obstacle_collision(p, heading, size, size, walkable).sum(), p)
        assert (torch.sign(-grad[..., 0]) == out).all() and (grad[..., 1].abs() < 1e-9).all()


def test_social_groups_keep_distance_and_leader_is_fixed():
    gen = torch.Generator().manual_seed(0)
    leader = line([0, 0], [1, 0])
    at_distance = torch.cat([leader, line([0, 1.5], [1, 1.5])]).detach().requires_grad_(True)
    assert G.social_groups(at_distance, [[0, 1]], gen).sum().item() == pytest.approx(0, abs=1e-9)
    far = torch.cat([leader, line([0, 3.0], [1, 3.0])]).detach().requires_grad_(True)
    loss = G.social_groups(far, [[0, 1]], gen)
    grad, = torch.autograd.grad(loss.sum(), far)
    assert loss[0].item() == 0 and loss[1].item() > 0
    assert torch.count_nonzero(grad[0]) == 0  # leader detached
    assert (grad[1, 0, :, 1] > 0).all()  # descent moves the member toward the leader (down in y)


def test_speed_losses():
    speeds = torch.full((1, 1, T), 1.0, dtype=torch.float64, requires_grad=True)
    assert G.target_speed(speeds, torch.tensor([1.0], dtype=torch.float64)).item() == 0
    g, = torch.autograd.grad(G.target_speed(speeds, torch.tensor([1.5], dtype=torch.float64)).sum(), speeds)
    assert (g < 0).all()  # descent speeds up
    assert G.speed_limit(speeds, 1.2).item() == 0
    g, = torch.autograd.grad(G.speed_limit(speeds, 0.8).sum(), speeds)
    assert (g > 0).all()  # descent slows down
    start = torch.zeros(1, 2, dtype=torch.float64)
    walking = line([0, 0], [1.0, 0])  # 1 m/s
    assert G.min_speed(walking, start, 0.5, DT).item() == 0
    standing = line([0, 0], [0.01, 0])
    moved, before, _ = descend(lambda p: G.min_speed(p, start, 0.5, DT), standing, lr=1e-3)
    assert before > 0.1 and moved[0, 0, -1, 0] > standing[0, 0, -1, 0]


def test_value_function_hook():
    pos = line([0, 0], [1, 0])
    plans = G.Plans(positions=pos, headings=torch.zeros(1, 1, T, dtype=torch.float64),
                    speeds=torch.ones(1, 1, T, dtype=torch.float64), start=torch.zeros(1, 2, dtype=torch.float64), dt=DT)
    critic = lambda p: -p.positions[..., 1].abs().sum(-1)  # prefers staying on y = 0
    assert G.value_function(plans, critic).item() == pytest.approx(1.0)
    off = line([0, 0.5], [1, 0.5])
    plans.positions = off
    loss = G.value_function(plans, critic)
    grad, = torch.autograd.grad(loss.sum(), off)
    assert loss.item() > 1.0 and (grad[..., 1] > 0).all()


def test_default_groups_and_total_loss():
    pos = np.array([[0, 0], [1, 0], [10, 0], [2.5, 0.5]], float)
    heading = np.array([0, 0.3, 0, np.pi])
    assert G.default_groups(pos, heading) == [[0, 1]]
    goal = torch.tensor([[2.0, 0.0]], dtype=torch.float64)
    pos_t = line([0, 1], [4, 1])
    plans = G.Plans(pos_t, torch.zeros(1, 1, T), torch.ones(1, 1, T), torch.zeros(1, 2), DT)
    obj = [G.Objective("waypoint", 10.0, lambda p: G.waypoint_any_time(p.positions, goal))]
    assert G.total_loss(obj, plans).item() == pytest.approx(10 * G.waypoint_any_time(pos_t, goal).item())
    masked = [G.Objective("waypoint", 10.0, obj[0].loss, agents=torch.tensor([False]))]
    assert G.total_loss(masked, plans).item() == 0


def test_filtering_per_agent_and_scene_wide():
    losses = {"waypoint": torch.tensor([[3.0, 1.0, 2.0], [0.5, 4.0, 0.1]])}
    assert choose(losses, 2, 3, True).tolist() == [1, 2]
    assert choose(losses, 2, 3, False).tolist() == [0, 0]
    losses["agent_avoidance"] = torch.zeros(2, 3)
    assert choose(losses, 2, 3, True).tolist() == [2, 2]  # column sums 3.5, 5.0, 2.1
