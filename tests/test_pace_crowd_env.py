"""Crowd training worlds: ORCA-planned clips walked together, bodies that collide, contacts that end episodes."""
import csv

import numpy as np
import pytest

from trace_pace_addon.pace.env import EnvConfig, TrackingEnv
from trace_pace_addon.pace.reference import CROWD_SPACING, crowd_paths
from trace_pace_addon.pace.train import TrainConfig, train, worker_env


def test_crowd_paths_cross_the_square_at_the_planning_clearance():
    pos, head = crowd_paths(np.random.default_rng(0), 6, seconds=10.0, centre=(30.0, 0.0), clearance=0.5)
    assert pos.shape == (6, 101, 2) and head.shape == (6, 101)
    gap = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(6)[:, :, None] * 99
    assert gap.min() > 1.0 - 0.02  # two 0.5 m discs
    assert np.all(np.abs(pos[:, 0] - (30.0, 0.0)) <= 3.5)  # starts in the square round the centre
    crossed = np.einsum("ad,ad->a", pos[:, -1] - pos[:, 0], (30.0, 0.0) - pos[:, 0])
    assert (crossed > 0).all()  # every agent heads through the middle


def _crowd_env(crowd: int) -> TrackingEnv:
    return TrackingEnv(EnvConfig(num_envs=4, clips_per_body=2, clip_seconds=3.0, crowd=crowd, seed=2))


def test_a_crowd_walks_its_scene_in_step_and_its_bodies_collide():
    env = _crowd_env(2)
    env.reset()
    assert env.frame[0] == env.frame[1] and env.frame[2] == env.frame[3]
    centres = env.state()[0][:, :2]
    assert abs(centres[2, 0] - centres[0, 0]) > CROWD_SPACING / 2  # crowds apart
    # push body 1 into body 0: a contact above 50 N with another body ends its episode
    pos, quat, hinges = (x.copy() for x in env.state()[:3])
    env.world.set_state(1, pos[0] + (0.15, 0.0, 0.0), quat[0], hinges[0])
    _, _, term, _, info = env.step(np.zeros((4, env.ACT_SIZE), np.float32))
    assert info["hit_agent"][:2].any() and term[:2].any()
    assert not info["hit_agent"][2:].any()
    assert env.frame[0] == env.frame[1]  # the failed body went back into its reference at the crowd's frame


def test_bodies_alone_pass_through_each_other():
    env = _crowd_env(0)
    env.reset()
    pos, quat, hinges = (x.copy() for x in env.state()[:3])
    env.world.set_state(1, pos[0] + (0.15, 0.0, 0.0), quat[0], hinges[0])
    env.step(np.zeros((4, env.ACT_SIZE), np.float32))
    assert not env.world.contacts().agent_force.any()  # no contact between bodies at all


def test_a_crowd_restarts_together_when_its_clip_ends():
    env = _crowd_env(2)
    env.reset()
    env.frame[:2] = env.bank.frames - 2  # the first crowd one step before its clip's end
    clip_before = env.crowd_clip.copy()
    _, _, term, trunc, _ = env.step(np.zeros((4, env.ACT_SIZE), np.float32))
    assert (term | trunc)[:2].all()
    assert env.frame[0] == env.frame[1] < env.bank.frames - 30
    assert env.clip[0] == env.clips_of[0][env.crowd_clip[0]] and env.clip[1] == env.clips_of[1][env.crowd_clip[0]]
    assert env.crowd_clip[1] == clip_before[1]


def test_crowd_workers_train_on_flat_ground_and_bad_crowds_are_refused():
    config = TrainConfig(workers=2, envs_per_worker=16, terrain_tiles=6, crowd=8, crowd_workers=1)
    first, second = worker_env(config, 0, 0), worker_env(config, 1, 0)
    assert (first.crowd, first.terrain_tiles) == (8, 0) and (second.crowd, second.terrain_tiles) == (0, 6)
    with pytest.raises(ValueError, match="crowd: 5 must divide num_envs"):
        worker_env(TrainConfig(envs_per_worker=16, crowd=5, crowd_workers=1), 0, 0)


def test_a_tiny_run_with_a_crowd_worker_logs_its_body_contacts(tmp_path):
    config = TrainConfig(workers=2, envs_per_worker=2, clips_per_body=1, steps_per_epoch=4, minibatches=2,
                         update_epochs=1, hidden=[32, 32], total_samples=2 * 4 * 4, crowd=2, crowd_workers=1,
                         terrain_tiles=2, checkpoint_minutes=100)
    train(config, tmp_path)
    rows = list(csv.DictReader((tmp_path / "progress.csv").open()))
    assert len(rows) == 2 and all(float(r["body_contacts_per_10s"]) >= 0 for r in rows)  # logged, not blank


def test_obstacle_worlds_put_boxes_in_every_crowds_square_that_plans_go_round_and_contacts_end_episodes():
    from shapely.geometry import Point, Polygon

    env = TrackingEnv(EnvConfig(num_envs=4, clips_per_body=1, clip_seconds=4.0, crowd=2, crowd_clearance=0.4,
                                obstacles=2, seed=3))
    assert [len(g) for g in env.crowd_obstacles] == [2, 2]
    for g, group in enumerate(env.crowd_obstacles):
        boxes = [Polygon(o) for o in group]
        assert all(abs(b.centroid.x - g * CROWD_SPACING) < 3.5 for b in boxes)
        for member in (2 * g, 2 * g + 1):  # the plans keep the ORCA disc off the boxes
            path = env.bank.plan_positions[env.clips_of[member][0]]
            assert min(b.distance(Point(p)) for b in boxes for p in path) > 0.4 - 0.05
    env.reset()
    # push body 0 into its crowd's first box: a contact above 50 N with an obstacle ends its episode
    pos, quat, hinges = (x.copy() for x in env.state()[:3])
    centre = Polygon(env.crowd_obstacles[0][0]).centroid
    env.world.set_state(0, (centre.x, centre.y, pos[0, 2]), quat[0], hinges[0])
    _, _, term, _, info = env.step(np.zeros((4, env.ACT_SIZE), np.float32))
    assert info["hit_obstacle"][0] and term[0] and not info["hit_obstacle"][2:].any()
    with pytest.raises(ValueError, match="obstacles: 2 needs crowd worlds"):
        EnvConfig(num_envs=4, obstacles=2).check()


def test_crowd_paths_find_goals_off_the_obstacles_where_the_far_side_is_blocked():
    box = [[-8.0, -8.0], [-0.5, -8.0], [-0.5, 8.0], [-8.0, 8.0]]  # the whole west of the square
    for seed in range(3):  # every goal across lies in the box: each agent gets a free spot instead
        pos, _ = crowd_paths(np.random.default_rng(seed), 4, seconds=2.0, clearance=0.3, obstacles=[box])
        assert pos.shape == (4, 21, 2) and (pos[..., 0] > -0.5).all()
