"""Motion on a scene's frames: resampling to its frame rate and numbering from its first frame.

Pure numpy (Blender's own Python imports it too), so the bake and the USD writer put the same pose on the
same frame number: frame `frame_start + k` shows the motion at t = k / fps.
"""
from __future__ import annotations

import numpy as np


def resample(root: np.ndarray, quats: np.ndarray, src_fps: float, dst_fps: float):
    """Root positions (N, F, 3) and joint quaternions (N, F, J, 4) resampled to dst_fps (lerp / nlerp).

    Frame k of the output is the motion at t = k / dst_fps, up to the last whole frame in the motion's span.
    """
    frames = root.shape[1]
    if abs(src_fps - dst_fps) < 1e-9:
        return root, quats
    duration = (frames - 1) / src_fps
    t = np.arange(int(np.floor(duration * dst_fps + 1e-9)) + 1) * (src_fps / dst_fps)
    i0 = np.minimum(np.floor(t).astype(int), frames - 1)
    i1 = np.minimum(i0 + 1, frames - 1)
    w = (t - i0)[None, :, None]
    root = root[:, i0] * (1 - w) + root[:, i1] * w
    a, b = quats[:, i0], quats[:, i1]
    b = np.where(np.sum(a * b, axis=-1, keepdims=True) < 0, -b, b)
    q = a * (1 - w[..., None]) + b * w[..., None]
    return root, q / np.linalg.norm(q, axis=-1, keepdims=True)
