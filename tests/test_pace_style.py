"""The style judge: features, windows, a discriminator that tells mocap from other motion, its reward."""
import numpy as np
import torch
from trace_pace_addon.motion.database import load_database
from trace_pace_addon.motion.skeleton import quat_about_z, quat_mul
from trace_pace_addon.pace import style


def test_features_ignore_heading_but_see_tilt():
    db = load_database()
    q = db.quats[:50].astype(np.float64)
    turned = q.copy()
    turned[:, 0] = quat_mul(quat_about_z(np.full(50, 1.3)), q[:, 0])
    np.testing.assert_allclose(style.frame_features(turned), style.frame_features(q), atol=1e-5)
    up = style.frame_features(q)[:, -3:]
    assert np.all(up[:, 1] > 0.9)  # mocap pelvis stands upright (Y up in the SMPL pelvis frame)


def test_mocap_windows_never_cross_a_clip():
    db = load_database()
    w = style.mocap_windows()
    per_clip = [max(int(np.sum(db.clip_index == c)) - style.WINDOW + 1, 0) for c in np.unique(db.clip_index)]
    assert w.shape == (sum(per_clip), style.WINDOW * style.FRAME_FEATURES)


def test_the_judge_rewards_mocap_over_a_hunched_copy():
    torch.set_num_threads(1)  # two threads on a busy machine run this 10x slower
    real = style.mocap_windows(stride=3)
    db = load_database()
    hunched = db.quats[:2000].astype(np.float64).copy()
    tilt = np.array([np.cos(0.3), np.sin(0.3), 0.0, 0.0])  # 35 degrees about the pelvis's x axis
    hunched[:, 0] = quat_mul(hunched[:, 0], tilt)
    fake = style.windows(style.frame_features(hunched), stride=3)
    disc = style.fit(real, fake, steps=300, seed=0, hidden=(64,), lr=1e-3)
    good, bad = style.score(disc, real), style.score(disc, fake)
    assert good["reward"] > bad["reward"] and good["mocap_share"] > 0.8 > 0.2 > bad["mocap_share"]


def test_amp_reward_matches_pacer():
    logits = torch.tensor([0.0, 20.0, -20.0])
    np.testing.assert_allclose(style.amp_reward(logits).numpy(), [2 * np.log(2), -2 * np.log(1e-4), 0.0], atol=1e-4)


def test_the_bundled_judge_prefers_motion_matching_to_the_trackers_walking():
    from trace_pace_addon.motion.kinematic import animate
    from trace_pace_addon.pace.follow import follow_plans
    from trace_pace_addon.pace.reference import random_paths, random_shapes

    torch.set_num_threads(1)
    rng = np.random.default_rng(3)
    pos, head = random_paths(rng, 2, 3.0, max_speed=1.5)
    pos = pos + np.array([[0.0, 0.0], [40.0, 0.0]])[:, None]
    shapes = random_shapes(rng, 2)
    judge = style.StyleScore()
    kinematic = judge.reward(animate(pos, head, 0.1, shapes, fps=30, seed=0))
    physics = judge.reward(follow_plans(pos, head, 0.1, shapes, fps=30, seed=0))
    assert kinematic > physics + 1.0
