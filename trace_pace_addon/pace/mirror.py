"""Left-right mirroring of the tracker's observations and actions, for PACER's symmetry loss.

A body's mirror image swaps its left and right joints and reflects it in its sagittal plane. Both the
observation (`Tracker.observe`) and the action (hinge residuals) are then the same values with some
swapped and some negated, so each mirror is a signed permutation: `x[..., index] * sign`.

Frames involved (humanoid.py, env.py):
- the heading frame: forward +X, lateral Y; a vector mirrors as (x, -y, z);
- body frames (world-aligned in the rest T-pose, facing -Y): lateral X. Angular quantities are
  pseudo-vectors: (wx, wy, wz) -> (wx, -wy, -wz); the hinges (SMPL x, y, z = body x, z, -y) mirror the
  same way: about x kept, about the other two negated, each Euler factor on its own;
- a rotation R from the body frame to the heading frame mirrors as M_heading R M_body, which flips the
  sign of the 6-D entries (r00, r11, r20) and keeps (r01, r10, r21).
`tests/test_pace_mirror.py` checks the whole map against a simulated body and its mirrored twin.
"""
from __future__ import annotations

import numpy as np
import torch

from ..motion.skeleton import MIRROR_JOINTS, NUM_JOINTS

_HINGE_SIGN = (1.0, -1.0, -1.0)
_VECTOR_SIGN = (1.0, -1.0, 1.0)  # a heading-frame vector
_ANGULAR_SIGN = (1.0, -1.0, -1.0)  # a body-frame angular velocity
_SIX_D_SIGN = (-1.0, 1.0, 1.0, -1.0, -1.0, 1.0)  # r00 r01 r10 r11 r20 r21
_KEY_SWAP = (0, 2, 1, 4, 3)  # env.KEY_BODIES: head, left/right wrist, left/right ankle


class _Builder:
    """Accumulates (index, sign) over the layout, block by block, in the observation's order."""

    def __init__(self):
        self.index: list[int] = []
        self.sign: list[float] = []

    def same(self, size: int) -> None:
        self._block(np.arange(size), np.ones(size))

    def signed(self, signs) -> None:
        self._block(np.arange(len(signs)), np.asarray(signs, float))

    def hinges(self) -> None:
        joints = MIRROR_JOINTS[1:] - 1  # hinge blocks of joints 1..23
        index = (3 * joints[:, None] + np.arange(3)).ravel()
        self._block(index, np.tile(_HINGE_SIGN, NUM_JOINTS - 1))

    def key_bodies(self) -> None:
        index = (3 * np.array(_KEY_SWAP)[:, None] + np.arange(3)).ravel()
        self._block(index, np.tile(_VECTOR_SIGN, len(_KEY_SWAP)))

    def _block(self, index: np.ndarray, sign: np.ndarray) -> None:
        base = len(self.index)
        self.index += list(base + index)
        self.sign += list(sign)

    def build(self) -> tuple[torch.Tensor, torch.Tensor]:
        assert sorted(self.index) == list(range(len(self.index)))
        return torch.tensor(self.index), torch.tensor(self.sign, dtype=torch.float32)


def _observation_map(shape_size: int) -> tuple[torch.Tensor, torch.Tensor]:
    b = _Builder()
    b.same(1)                  # pelvis height above ground
    b.signed(_SIX_D_SIGN)      # pelvis rotation, heading frame
    b.signed(_VECTOR_SIGN)     # pelvis velocity, heading frame
    b.signed(_ANGULAR_SIGN)    # pelvis angular velocity, body frame
    b.hinges()                 # hinge angles
    b.hinges()                 # hinge velocities
    b.key_bodies()             # key bodies from the pelvis
    b.hinges()                 # reference hinge offsets
    b.signed(_VECTOR_SIGN)     # reference pelvis offset
    b.same(1)                  # reference pelvis height
    b.signed(_SIX_D_SIGN)      # reference pelvis rotation
    b.signed(_VECTOR_SIGN)     # reference pelvis velocity
    b.key_bodies()             # reference key bodies
    b.same(shape_size + 1)     # body shape (symmetric) and assist level
    return b.build()


def _action_map() -> tuple[torch.Tensor, torch.Tensor]:
    b = _Builder()
    b.hinges()
    return b.build()


OBS_INDEX, OBS_SIGN = _observation_map(shape_size=10)
ACT_INDEX, ACT_SIGN = _action_map()


def mirror_obs(obs: torch.Tensor) -> torch.Tensor:
    return obs[..., OBS_INDEX] * OBS_SIGN


def mirror_act(act: torch.Tensor) -> torch.Tensor:
    return act[..., ACT_INDEX] * ACT_SIGN
