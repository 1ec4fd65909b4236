"""The task value for TRACE's value guidance: returns, features, differentiability."""
import numpy as np
import pytest
import torch

from trace_pace_addon.pace import value
from trace_pace_addon.pace.value import CUT, FAILED, GAMMA, NEAR, TaskValue, ValueGuidance, discounted, nearest_other
from trace_pace_addon.terrain import Heightfield
from trace_pace_addon.trace.guidance import Plans


def test_discounted_returns_stop_at_failures_and_distrust_cut_episodes():
    steps = 400
    rewards = np.ones((steps, 2))
    ends = np.zeros((steps, 2), int)
    ends[9, 0] = FAILED  # env 0 fails at step 9: its first returns are exact and short
    ends[300, 1] = CUT  # env 1 hits a time limit at step 300
    ret, valid = discounted(rewards, ends)
    assert ret[9, 0] == pytest.approx((1 - GAMMA) * 1.0)
    assert ret[0, 0] == pytest.approx((1 - GAMMA) * sum(GAMMA ** k for k in range(10)))
    assert valid[:10, 0].all()
    assert valid[0, 1] and not valid[250, 1]  # 250 is within 2 / (1 - gamma) steps of the cut
    assert not valid[-1].any()  # the end of the data is not a horizon


def _plans(heading=0.0, speed=1.2, n=2, s=3):
    t = (torch.arange(52) + 1) * 0.1
    pos = torch.stack([speed * t * np.cos(heading), speed * t * np.sin(heading)], -1).expand(n, s, 52, 2).clone()
    start = torch.tensor([[3.0, 1.0], [0.0, 0.0]])[:n]
    pos = pos + start[:, None, None, :]
    return Plans(positions=pos.requires_grad_(True), headings=torch.full((n, s, 52), heading),
                 speeds=torch.full((n, s, 52), speed), start=start, dt=0.1)


def test_value_guidance_is_differentiable_in_the_plan_and_the_terrain(tmp_path):
    path = _value_file(tmp_path, others=False)  # the plan alone: others have their own test
    slope = Heightfield((-10.0, -10.0), 0.5, np.tile(np.linspace(0.0, 4.0, 41), (41, 1)))
    guide = ValueGuidance(path, slope)
    plans = _plans()
    v = guide(plans)
    assert v.shape == (2, 3) and ((v > 0) & (v < 1)).all()
    v.sum().backward()
    grad = plans.positions.grad
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0
    # Only the ten points 0.5 s apart are read, so the other frames get no gradient.
    read = torch.zeros(52, dtype=bool)
    read[torch.arange(1, 11) * 5 - 1] = True
    assert grad[..., ~read, :].abs().max() == 0
    # The plan is seen from the body: the same plan turned and moved elsewhere on flat ground has the same value.
    flat = ValueGuidance(path, None)
    a = flat(_plans(heading=0.0))
    b = flat(_plans(heading=1.0))
    torch.testing.assert_close(a, b, atol=1e-5, rtol=0)


def test_value_training_refuses_too_short_a_collection(tmp_path):
    with pytest.raises(SystemExit, match="--steps above"):
        value.main(["--out", str(tmp_path / "v.pt"), "--steps", "20", "--envs", "2", "--terrain-tiles", "0",
                    "--crowd", "0"])
    assert not (tmp_path / "v.pt").exists()


def test_value_training_names_envs_that_crowds_cannot_divide(tmp_path, capsys):
    with pytest.raises(SystemExit):
        value.main(["--out", str(tmp_path / "v.pt"), "--envs", "6", "--crowd", "4"])
    assert "--envs (6) must be a multiple of --crowd (4)" in capsys.readouterr().err


def test_nearest_other_reads_the_closest_agent_per_point_in_the_heading_frame():
    points = torch.zeros(1, 10, 2)
    others = torch.zeros(1, 3, 10, 2)
    others[0, 0, :, 0] = 2.0  # 2 m along world +x
    others[0, 1, :, 1] = torch.linspace(0.5, 5.0, 10)  # along +y, moving away
    others[0, 2, :, 0] = -0.2  # the closest, but not present (the agent itself)
    present = torch.tensor([[True, True, False]])
    heading = torch.tensor([np.pi / 2])  # facing +y: world +y is ahead (local +x), world +x is to the right (-y)
    f = nearest_other(points, others, present, torch.cos(heading), torch.sin(heading))[0]
    near_y = others[0, 1, :, 1] < 2.0
    d = torch.where(near_y, others[0, 1, :, 1], torch.tensor(2.0))
    torch.testing.assert_close(f[:, 0], torch.exp(-(d / NEAR) ** 2))
    length = (f[:, 0] * d / torch.sqrt(d ** 2 + 0.01))[:, None]  # a unit vector softened within 0.3 m
    torch.testing.assert_close(f[near_y, 1:], length[near_y] * torch.tensor([1.0, 0.0]), atol=1e-6, rtol=0)
    torch.testing.assert_close(f[~near_y, 1:], length[~near_y] * torch.tensor([0.0, -1.0]), atol=1e-6, rtol=0)
    alone = nearest_other(points, others, torch.zeros(1, 3, dtype=torch.bool), torch.ones(1), torch.zeros(1))
    assert (alone == 0).all()


def _value_file(tmp_path, others: bool, name="value.pt", obstacles: bool = False):
    torch.manual_seed(0)
    v = TaskValue(others=others, obstacles=obstacles)
    path = tmp_path / name
    data = {"model": v.state_dict(), "hidden": list(v.hidden), "info": "{}"}
    if others:  # files from before the value read other agents have no "others" key
        data["others"] = True
    if obstacles:  # nor, from before it read obstacles, an "obstacles" key
        data["obstacles"] = True
    torch.save(data, path)
    return path


def test_a_value_that_reads_others_moves_a_plan_with_respect_to_the_other_agents_plan(tmp_path):
    guide = ValueGuidance(_value_file(tmp_path, others=True))
    plans = _plans(n=2)
    plans.positions.data[1] = plans.positions.data[0] + torch.tensor([0.0, 0.6])  # agent 1 walks 0.6 m beside 0
    v = guide(plans)
    v.sum().backward()
    assert torch.isfinite(plans.positions.grad).all()
    # agent 0's value depends on where agent 1's plan is: move 1 far away and it changes
    far = _plans(n=2)
    far.positions.data[1] = far.positions.data[0] + torch.tensor([0.0, 30.0])
    assert not torch.allclose(guide(far)[0], v[0].detach())
    # a single agent has no others and no NaN gradient
    one = _plans(n=1, s=2)
    guide(one).sum().backward()
    assert torch.isfinite(one.positions.grad).all()


def test_a_value_file_from_before_others_still_loads_and_ignores_them(tmp_path):
    guide = ValueGuidance(_value_file(tmp_path, others=False, name="old.pt"))
    assert not guide.value.others
    near = _plans(n=2)
    near.positions.data[1] = near.positions.data[0] + torch.tensor([0.0, 0.6])
    far = _plans(n=2)
    far.positions.data[1] = far.positions.data[0] + torch.tensor([0.0, 30.0])
    torch.testing.assert_close(guide(near)[0], guide(far)[0])


def test_fitting_features_read_the_other_member_of_each_crowd_and_nobody_for_bodies_alone():
    from trace_pace_addon.pace.env import EnvConfig, TrackingEnv
    env = TrackingEnv(EnvConfig(num_envs=4, clips_per_body=1, crowd=2, crowd_clearance=0.3, seed=0))
    env.reset()
    f = value._env_features(env, value.ObstacleEdges())
    assert f.shape == (4, value.FEATURES + value.OTHER_FEATURES + value.OBSTACLE_FEATURES)
    assert (f[:, value.FEATURES + value.OTHER_FEATURES:] == 0).all()  # a world without obstacles
    pts = value.plan_points(env)
    for a, b in ((0, 1), (1, 0), (2, 3), (3, 2)):  # crowds {0, 1} and {2, 3}
        d = np.linalg.norm(pts[a] - pts[b], axis=-1)
        np.testing.assert_allclose(f[a, value.FEATURES:value.FEATURES + value.OTHER_FEATURES:3], np.exp(-(d / NEAR) ** 2), atol=1e-5)
    alone = TrackingEnv(EnvConfig(num_envs=2, clips_per_body=1, seed=0))
    alone.reset()
    assert (value._env_features(alone, value.ObstacleEdges())[:, value.FEATURES:] == 0).all()


def test_nearest_obstacle_reads_the_closest_footprint_edge_per_point_in_the_heading_frame():
    edges = value.ObstacleEdges([[[1.0, -1.0], [3.0, -1.0], [3.0, 1.0], [1.0, 1.0]],  # a box 1 m ahead along +x
                                 [[-10.0, -10.0], [-9.0, -10.0], [-9.0, -9.0]]])  # a triangle far away
    points = torch.tensor([[[0.0, 0.0], [2.0, 0.0], [2.0, 0.9], [0.0, 3.0]]])  # before, inside, inside, beside
    facing_y = torch.tensor([np.pi / 2])
    f = value.nearest_obstacle(points, edges, torch.cos(facing_y), torch.sin(facing_y))[0]
    d = torch.tensor([1.0, 0.0, 0.0, np.hypot(1.0, 2.0)])  # inside a footprint counts as touching it
    torch.testing.assert_close(f[:, 0], torch.exp(-(d / NEAR) ** 2).float())
    # the box lies along world +x, which is to the right (local -y) of a body facing +y
    torch.testing.assert_close(f[0, 1:], f[0, 0] / np.sqrt(1.01) * torch.tensor([0.0, -1.0]), atol=1e-6, rtol=0)
    assert (value.nearest_obstacle(points, value.ObstacleEdges(), torch.ones(1), torch.zeros(1)) == 0).all()


def test_a_value_that_reads_obstacles_is_differentiable_in_the_plan_and_sees_the_scenes_obstacles(tmp_path):
    path = _value_file(tmp_path, others=True, obstacles=True)
    box = np.array([[1.0, -1.5], [4.0, -1.5], [4.0, -0.5], [1.0, -0.5]])  # beside agent 1's line (y = 0), 0.5 m off
    guide = ValueGuidance(path, obstacles=[box])
    plans = _plans()
    v = guide(plans)
    v.sum().backward()
    assert torch.isfinite(plans.positions.grad).all() and plans.positions.grad[1].abs().sum() > 0
    open_ground = ValueGuidance(path)
    assert not torch.allclose(open_ground(_plans()), v.detach())
    far = ValueGuidance(path, obstacles=[box + (0.0, -60.0)])  # too far to be read
    torch.testing.assert_close(open_ground(_plans()), far(_plans()))


def test_a_value_fitted_without_obstacle_worlds_reads_no_obstacle_columns():
    rng = np.random.default_rng(0)
    feats = rng.normal(size=(200, value.FEATURES + value.OTHER_FEATURES)).astype(np.float32)
    v, held = value.fit(feats, rng.uniform(0, 1, 200), epochs=1, obstacles=False)
    assert not v.obstacles and v.net[0].in_features == value.FEATURES + value.OTHER_FEATURES
    assert np.isfinite(held)
