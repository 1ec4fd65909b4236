"""AMP style reward for PPO: an online discriminator between mocap windows and the policy's own motion.

PACER's reward is task + style, where style is the AMP reward r = -2 log(max(1 - D, 1e-4)) of the last
10 frames (reference/PACER.md). The discriminator, its features and its loss are the style judge's
(`style.py`: 10-frame windows of joint rotations and pelvis tilt, binary cross-entropy, gradient penalty
5 on the mocap side); here it keeps learning while the policy trains, and each humanoid's reward comes
from a rolling window of its last frames. A new episode starts its window filled with its first frame.

Used by `train.py` when `style_weight` > 0 (the fine-tune stage of the CPU route); the frozen judge
that scores the tables (assets/pace/style.pt) stays separate, so scores stay comparable.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .humanoid import hinge_quaternions, pelvis_quaternion
from .style import FRAME_FEATURES, GRADIENT_PENALTY, WINDOW, Discriminator, amp_reward, frame_features


def pose_features(root_quat: np.ndarray, hinges: np.ndarray) -> np.ndarray:
    """(N, FRAME_FEATURES) style features of simulated bodies (MuJoCo root quaternions, hinge angles)."""
    quats = np.concatenate([pelvis_quaternion(root_quat)[:, None], hinge_quaternions(hinges)], axis=1)
    return frame_features(quats)


class StyleReward:
    """Per-humanoid rolling windows, their AMP reward, and the discriminator's online updates."""

    def __init__(self, mocap: np.ndarray, num_envs: int, hidden=(512, 256), lr: float = 1e-4, batch: int = 512,
                 updates: int = 4):
        self.disc = Discriminator(hidden)
        self.disc.mean.copy_(torch.from_numpy(mocap.mean(0)))  # normalised by the mocap side, which never moves
        self.disc.std.copy_(torch.from_numpy(mocap.std(0) + 1e-3))
        self.mocap = torch.from_numpy(mocap)
        self.optimizer = torch.optim.Adam(self.disc.parameters(), lr=lr, weight_decay=1e-4)
        self.batch, self.updates = batch, updates
        self.history = np.zeros((num_envs, WINDOW, FRAME_FEATURES), np.float32)
        self.seen: list[np.ndarray] = []

    def restart(self, features: np.ndarray, envs: np.ndarray) -> None:
        """Fill the windows of `envs` (k,) with their first frame `features` (k, FRAME_FEATURES)."""
        self.history[envs] = features[:, None]

    def step(self, features: np.ndarray) -> np.ndarray:
        """Append each humanoid's new frame; the (N,) AMP reward of its window, which is kept for the update."""
        self.history = np.concatenate([self.history[:, 1:], features[:, None]], axis=1)
        window = self.history.reshape(len(self.history), -1)
        self.seen.append(window.copy())
        with torch.no_grad():
            return amp_reward(self.disc(torch.from_numpy(window))).numpy()

    def update(self) -> dict:
        """Discriminator steps on the windows seen since the last update against mocap windows."""
        fake = torch.from_numpy(np.concatenate(self.seen))
        self.seen = []
        bce = nn.BCEWithLogitsLoss()
        losses, real_share, fake_share = [], [], []
        for _ in range(self.updates):
            real = self.mocap[torch.randint(len(self.mocap), (self.batch,))].requires_grad_(True)
            f = fake[torch.randint(len(fake), (self.batch,))]
            lr, lf = self.disc(real), self.disc(f)
            loss = bce(lr, torch.ones_like(lr)) + bce(lf, torch.zeros_like(lf))
            grad, = torch.autograd.grad(lr.sum(), real, create_graph=True)
            loss = loss + GRADIENT_PENALTY * grad.pow(2).sum(-1).mean()
            self.optimizer.zero_grad()
            loss.backward()
            self.optimizer.step()
            losses.append(loss.item())
            real_share.append((lr > 0).float().mean().item())
            fake_share.append((lf > 0).float().mean().item())
        return {"disc_loss": float(np.mean(losses)), "mocap_judged_mocap": float(np.mean(real_share)),
                "policy_judged_mocap": float(np.mean(fake_share))}

    def state_dict(self) -> dict:
        return {"disc": self.disc.state_dict(), "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.disc.load_state_dict(state["disc"])
        self.optimizer.load_state_dict(state["optimizer"])
