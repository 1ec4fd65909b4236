"""Style score: an AMP discriminator over 10-frame windows of pose, and PACER's discriminator reward.

PACER's Tables 3 and 4 report the mean AMP reward r = -2 log(max(1 - D, 1e-4)) of the motion, where D is
the probability a discriminator gives that a 10-frame window came from mocap. Our tracker is trained
without a discriminator (reference/PACER.md, step 2), so the style score gets its own: trained once on
mocap windows (the motion database's clips, mirrored ones included) against windows of the bundled
tracker's physics rollouts on PACER's random paths, then frozen, so every row of a table is scored by the
same judge. A motion that looks more like mocap than the tracker's own walking scores higher.

Features per frame: every joint's local rotation but the pelvis's (6D, 23 joints) and the pelvis tilt
(the world's up axis in the pelvis frame). Root translation is left out: the mocap database stores it
relative to a smoothed root, and how the root moves is what the following error measures.

    python -m trace_pace_addon train pace-style --out assets/pace/style.pt

`StyleScore(path).reward(motion)` -> mean reward of a motion dict's windows (`joint_quaternions` (N, F, 24, 4)).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..motion.database import load_database
from ..motion.skeleton import quat_conj, quat_rotate, quat_to_matrix
from .policy import mlp

DEFAULT_STYLE = Path(__file__).resolve().parents[2] / "assets" / "pace" / "style.pt"
WINDOW = 10  # frames at 30 Hz (PACER's AMP observation)
FRAME_FEATURES = 23 * 6 + 3
UP = np.array([0.0, 0.0, 1.0])
REWARD_SCALE = 2.0
GRADIENT_PENALTY = 5.0


def frame_features(quats: np.ndarray) -> np.ndarray:
    """(..., 24, 4) joint quaternions (pelvis in the world, Z up) -> (..., 141)."""
    local = quat_to_matrix(quats[..., 1:, :])[..., :, :2].reshape(quats.shape[:-2] + (23 * 6,))
    tilt = quat_rotate(quat_conj(quats[..., 0, :]), np.broadcast_to(UP, quats.shape[:-2] + (3,)))
    return np.concatenate([local, tilt], axis=-1).astype(np.float32)


def windows(features: np.ndarray, stride: int = 1) -> np.ndarray:
    """(F, D) consecutive frames -> (M, WINDOW * D) windows starting every `stride` frames."""
    starts = np.arange(0, len(features) - WINDOW + 1, stride)
    return features[starts[:, None] + np.arange(WINDOW)].reshape(len(starts), -1)


def motion_windows(quats: np.ndarray, stride: int = 1) -> np.ndarray:
    """(N, F, 24, 4) motion of N agents -> every agent's windows, stacked."""
    parts = [windows(frame_features(q), stride) for q in quats if len(q) >= WINDOW]
    return np.concatenate(parts) if parts else np.zeros((0, WINDOW * FRAME_FEATURES), np.float32)


def mocap_windows(stride: int = 1) -> np.ndarray:
    """Windows of the motion database's clips (never across a clip boundary); the database's pelvis is
    relative to the root heading, which leaves the tilt unchanged."""
    db = load_database()
    feats = frame_features(db.quats)
    return np.concatenate([windows(feats[db.clip_index == c], stride) for c in np.unique(db.clip_index)
                           if np.sum(db.clip_index == c) >= WINDOW])


class Discriminator(nn.Module):
    def __init__(self, hidden=(512, 256)):
        super().__init__()
        self.hidden = tuple(hidden)
        self.register_buffer("mean", torch.zeros(WINDOW * FRAME_FEATURES))
        self.register_buffer("std", torch.ones(WINDOW * FRAME_FEATURES))
        self.net = mlp([WINDOW * FRAME_FEATURES, *hidden, 1])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Logits: > 0 says mocap."""
        return self.net((x - self.mean) / self.std).squeeze(-1)


def amp_reward(logits: torch.Tensor) -> torch.Tensor:
    prob = torch.sigmoid(logits)
    return -REWARD_SCALE * torch.log(torch.clamp(1 - prob, min=1e-4))


def fit(real: np.ndarray, fake: np.ndarray, steps: int = 3000, batch: int = 256, seed: int = 0,
        hidden=(512, 256), lr: float = 3e-4) -> Discriminator:
    """Binary cross-entropy, mocap = 1, with AMP's gradient penalty on the mocap windows."""
    torch.manual_seed(seed)
    disc = Discriminator(hidden)
    both = np.concatenate([real, fake])
    disc.mean.copy_(torch.from_numpy(both.mean(0)))
    disc.std.copy_(torch.from_numpy(both.std(0) + 1e-3))
    real_t, fake_t = torch.from_numpy(real), torch.from_numpy(fake)
    opt = torch.optim.Adam(disc.parameters(), lr=lr, weight_decay=1e-4)
    bce = nn.BCEWithLogitsLoss()
    for _ in range(steps):
        r = real_t[torch.randint(len(real_t), (batch,))].requires_grad_(True)
        f = fake_t[torch.randint(len(fake_t), (batch,))]
        lr, lf = disc(r), disc(f)
        loss = bce(lr, torch.ones_like(lr)) + bce(lf, torch.zeros_like(lf))
        grad, = torch.autograd.grad(lr.sum(), r, create_graph=True)
        loss = loss + GRADIENT_PENALTY * grad.pow(2).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    disc.eval()
    return disc


def score(disc: Discriminator, x: np.ndarray) -> dict:
    with torch.no_grad():
        logits = disc(torch.from_numpy(x))
    return {"reward": float(amp_reward(logits).mean()), "mocap_share": float((logits > 0).float().mean())}


class StyleScore:
    """The frozen judge: `reward(motion)` is the mean AMP reward over every window of every agent."""

    def __init__(self, path=None):
        from ..assets_check import verify_asset
        from ..pipeline import UNREADABLE, unreadable_asset
        path = Path(path or DEFAULT_STYLE)
        verify_asset(path)
        try:
            data = torch.load(path, map_location="cpu", weights_only=True)
            self.disc = Discriminator(data["hidden"])
            self.disc.load_state_dict(data["model"])
        except UNREADABLE as e:
            raise unreadable_asset("style discriminator", path, e, "restore it (git checkout assets/pace) or "
                                   "make it with train pace-style") from None
        self.disc.eval()
        self.info = json.loads(data.get("info", "{}"))

    def reward(self, motion: dict, frames=None) -> float:
        """Mean reward over the motion's windows; `frames` (N,) keeps only each agent's first frames (its
        motion before it fell: the judge never saw lying bodies and may score them high)."""
        quats = np.asarray(motion["joint_quaternions"], np.float64)
        if frames is not None:
            quats = [q[:int(n)] for q, n in zip(quats, frames)]
        x = motion_windows(quats, stride=2)
        return score(self.disc, x)["reward"] if len(x) else float("nan")


def rollout_windows(policy_path, agents: int, seconds: float, seed: int) -> np.ndarray:
    """Windows of the tracker following PACER's random paths on flat ground (apart, so nobody collides)."""
    from .follow import follow_plans
    from .reference import random_paths, random_shapes
    rng = np.random.default_rng(seed)
    pos, head = random_paths(rng, agents, seconds, max_speed=2.0)
    pos = pos + np.stack([np.arange(agents) * 40.0, np.zeros(agents)], -1)[:, None]
    out = follow_plans(pos, head, 0.1, random_shapes(rng, agents), fps=30, seed=seed, policy_path=policy_path)
    return motion_windows(out["joint_quaternions"].astype(np.float64))


def _split(x: np.ndarray, rng: np.random.Generator, held: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    order = rng.permutation(len(x))
    k = int(len(x) * held)
    return x[order[k:]], x[order[:k]]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m trace_pace_addon train pace-style", description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", default=None, help="tracker weights (default assets/pace/tracker.pt)")
    p.add_argument("--out", required=True)
    p.add_argument("--agents", type=int, default=30)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--rollouts", type=int, default=2, help="rollouts of the tracker for the non-mocap side")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    start = time.time()
    rng = np.random.default_rng(args.seed)
    real_train, real_held = _split(mocap_windows(), rng)
    fake = np.concatenate([rollout_windows(args.policy, args.agents, args.seconds, args.seed + r)
                           for r in range(args.rollouts)])
    fake_train, fake_held = _split(fake, rng)
    disc = fit(real_train, fake_train, args.steps, seed=args.seed)
    info = {"mocap_windows": int(len(real_train)), "rollout_windows": int(len(fake_train)),
            "held_out_mocap": score(disc, real_held), "held_out_rollouts": score(disc, fake_held),
            "minutes": round((time.time() - start) / 60, 1), "command": "train pace-style " + " ".join(argv or [])}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"model": disc.state_dict(), "hidden": list(disc.hidden), "info": json.dumps(info)}, out)
    from ..assets_check import update_checksums
    update_checksums(out.parent)  # a judge written into assets/ passes verify_asset on load
    print(json.dumps(info))
    return 0
