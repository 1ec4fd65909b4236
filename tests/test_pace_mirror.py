"""The symmetry loss's mirror maps, checked against physics: a body and its mirror image, simulated side
by side, must observe mirrored observations, and mirrored actions must keep them mirrored."""
import dataclasses

import numpy as np
import torch

from trace_pace_addon.motion.body import BodyShape
from trace_pace_addon.motion.skeleton import MIRROR_JOINTS
from trace_pace_addon.pace.env import Tracker
from trace_pace_addon.pace.mirror import ACT_INDEX, mirror_act, mirror_obs
from trace_pace_addon.pace.policy import ActorCritic
from trace_pace_addon.pace.reference import ReferenceBank, make_bank
from trace_pace_addon.pace.train import TrainConfig, ppo_update, symmetry_error
from trace_pace_addon.pace.world import build_world

SHAPE = BodyShape(height=1.65, leg_ratio=1.1, shoulder_width=1.1)
FLIP = np.array([-1.0, 1.0, 1.0])  # the world's mirror: x -> -x


def _mirror_hinges(h: np.ndarray) -> np.ndarray:
    return mirror_act(torch.from_numpy(h)).numpy()


def _mirror_bank(bank: ReferenceBank) -> ReferenceBank:
    """Every clip reflected in the world plane x = 0 (so its body is the mirror image)."""
    q = bank.root_quat * [1.0, 1.0, -1.0, -1.0]  # M R M for M = diag(-1, 1, 1)
    return dataclasses.replace(
        bank, root_pos=bank.root_pos * FLIP, root_quat=q, hinges=_mirror_hinges(bank.hinges),
        root_vel=bank.root_vel * FLIP, root_angvel=bank.root_angvel * [1.0, -1.0, -1.0],
        hinge_vel=_mirror_hinges(bank.hinge_vel), bodies=bank.bodies[:, :, MIRROR_JOINTS] * FLIP,
        plan_positions=bank.plan_positions * FLIP[:2])


def _twins(seed=3):
    bank = make_bank([SHAPE], 1, np.random.default_rng(seed), seconds=4.0, max_speed=1.8)
    mirrored = _mirror_bank(bank)
    both = ReferenceBank(**{f.name: np.concatenate([getattr(bank, f.name), getattr(mirrored, f.name)])
                            for f in dataclasses.fields(ReferenceBank)})
    both.owner[:] = [0, 1]
    world = build_world([SHAPE, SHAPE], collide_agents=False)
    tracker = Tracker(world, both, [SHAPE, SHAPE], assist=0.3)
    tracker.place(np.array([0, 1]), np.array([0, 1]), np.array([20, 20]))
    return tracker


def test_maps_are_signed_permutations_of_the_whole_layout_and_their_own_inverse():
    obs = torch.randn(5, Tracker.OBS_SIZE)
    act = torch.randn(5, Tracker.ACT_SIZE)
    assert mirror_obs(obs).shape == obs.shape and mirror_act(act).shape == act.shape
    torch.testing.assert_close(mirror_obs(mirror_obs(obs)), obs)
    torch.testing.assert_close(mirror_act(mirror_act(act)), act)
    assert not torch.allclose(mirror_obs(obs), obs)
    assert ACT_INDEX[0] == 3  # left hip x <- right hip x


def test_a_body_and_its_mirror_image_observe_mirrored_observations():
    tracker = _twins()
    obs = torch.from_numpy(tracker.observe())
    torch.testing.assert_close(obs[1], mirror_obs(obs[0]), atol=1e-4, rtol=0)


def test_mirrored_actions_keep_the_twins_mirrored_under_physics():
    tracker = _twins()
    rng = np.random.default_rng(0)
    for _ in range(8):  # 0.27 s of perturbed tracking, contacts and the assist included
        a = rng.normal(0, 0.5, Tracker.ACT_SIZE)
        tracker.advance(np.stack([a, _mirror_hinges(a)]))
    obs = torch.from_numpy(tracker.observe())
    assert torch.abs(obs[0] - obs[1]).max() > 0.1  # the state is not trivially symmetric
    torch.testing.assert_close(obs[1], mirror_obs(obs[0]), atol=2e-3, rtol=0)


def test_the_symmetry_loss_makes_a_policy_symmetric():
    torch.manual_seed(0)
    policy = ActorCritic(Tracker.OBS_SIZE, Tracker.ACT_SIZE, (64, 64))
    with torch.no_grad():
        policy.actor[-1].weight.normal_(0, 0.3)
    obs = torch.randn(256, Tracker.OBS_SIZE)
    before = symmetry_error(policy, obs).item()
    config = TrainConfig(symmetry_weight=1.0, minibatches=2, update_epochs=20, target_kl=1e9)
    optimizer = torch.optim.Adam(policy.parameters(), lr=1e-3)
    with torch.no_grad():
        actions = policy.act(obs)
        logp = policy.distribution(obs).log_prob(actions).sum(-1)
    zero = torch.zeros(256)
    stats = ppo_update(policy, optimizer, (obs, actions, logp, zero, zero), config)
    after = symmetry_error(policy, obs).item()
    assert after < 0.2 * before
    assert stats["symmetry"] > 0
