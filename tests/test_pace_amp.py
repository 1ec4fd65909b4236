"""The AMP style reward: simulated poses in the judge's features, rolling windows, an online discriminator,
and a tiny PPO run with the style reward and the symmetry loss on (checkpoint and resume included)."""
import csv

import numpy as np
import pytest
import torch

from trace_pace_addon.motion.body import BodyShape
from trace_pace_addon.motion.kinematic import animate
from trace_pace_addon.pace.amp import StyleReward, pose_features
from trace_pace_addon.pace.env import EnvConfig, Tracker, TrackingEnv
from trace_pace_addon.pace.humanoid import CONTROL_HZ
from trace_pace_addon.pace.reference import PLAN_DT, bank_from_motion, random_paths
from trace_pace_addon.pace.style import FRAME_FEATURES, WINDOW, frame_features, mocap_windows
from trace_pace_addon.pace.train import TrainConfig, train
from trace_pace_addon.pace.world import build_world


def test_a_simulated_body_has_the_style_features_of_the_motion_it_was_placed_in():
    shape = BodyShape(height=1.8)
    pos, head = random_paths(np.random.default_rng(2), 1, 3.0, max_speed=1.5)
    motion = animate(pos, head, PLAN_DT, [shape], fps=CONTROL_HZ, seed=0)
    bank = bank_from_motion(motion, np.zeros(1, int), pos)
    tracker = Tracker(build_world([shape]), bank, [shape])
    tracker.place(np.array([0]), np.array([0]), np.array([40]))
    _, quat, hinges = tracker.state()[:3]
    expected = frame_features(motion["joint_quaternions"][:, 40].astype(np.float64))
    np.testing.assert_allclose(pose_features(quat, hinges), expected, atol=1e-5)


@pytest.mark.parametrize("seed", [0, 1])
def test_windows_roll_and_the_discriminator_learns_to_tell_mocap_from_a_t_pose(seed):
    torch.manual_seed(seed)
    mocap = mocap_windows(stride=5)
    style = StyleReward(mocap, num_envs=3, hidden=(64, 64), lr=1e-3, batch=128, updates=5)
    t_pose = np.zeros((3, 24, 4))
    t_pose[..., 0] = 1.0
    frozen = frame_features(t_pose)  # arms out, standing still: nothing in the mocap looks like it
    style.restart(frozen, np.arange(3))
    np.testing.assert_array_equal(style.history[1], np.repeat(frozen[1:2], WINDOW, 0))
    moved = frozen + 1.0
    style.step(moved)
    np.testing.assert_array_equal(style.history[:, -1], moved)
    np.testing.assert_array_equal(style.history[:, 0], frozen)
    for _ in range(30):
        for _ in range(4):
            style.step(frozen)
        stats = style.update()
    with torch.no_grad():
        from trace_pace_addon.pace.style import amp_reward
        real = amp_reward(style.disc(torch.from_numpy(mocap[:200]))).mean().item()
    fake = style.step(frozen).mean()
    assert real > fake + 1.0
    assert stats["policy_judged_mocap"] < 0.2 and stats["mocap_judged_mocap"] > stats["policy_judged_mocap"] + 0.3


def test_the_env_reports_each_bodys_frame_and_the_first_frame_of_restarted_ones():
    env = TrackingEnv(EnvConfig(num_envs=2, clips_per_body=1, clip_seconds=2.0, style_features=True, seed=1))
    env.reset()
    restarted = 0
    for _ in range(40):  # 2 s clips: both end within 40 steps
        _, _, term, trunc, info = env.step(np.zeros((2, Tracker.ACT_SIZE)))
        assert info["style_frame"].shape == (2, FRAME_FEATURES)
        done = term | trunc
        if done.any():
            restarted += 1
            np.testing.assert_allclose(info["style_restart"], env.pose_features()[done])
    assert restarted > 0


def test_a_tiny_run_with_style_and_symmetry_trains_checkpoints_and_resumes(tmp_path):
    config = TrainConfig(workers=1, envs_per_worker=2, clips_per_body=1, steps_per_epoch=4, minibatches=2,
                         update_epochs=1, hidden=[32, 32], total_samples=2 * 4 * 2, style_weight=0.1,
                         symmetry_weight=0.5, checkpoint_minutes=100)
    train(config, tmp_path)
    saved = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert saved["state"]["epoch"] == 2 and "disc" in saved["style"]
    train(TrainConfig(**{**config.__dict__, "total_samples": 2 * 4 * 3}), tmp_path)
    rows = list(csv.DictReader((tmp_path / "progress.csv").open()))
    assert [r["epoch"] for r in rows] == ["1", "2", "3"]
    assert all(float(r["style_reward"]) > 0 and float(r["symmetry"]) >= 0 for r in rows)  # logged, not blank
