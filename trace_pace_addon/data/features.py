"""The model's history inputs, defined once for the training samples (`samples.py`) and the planner
(`trace/planner.py`): per frame 8 features in the frame of the agent at its current position and heading,
for the agent itself and for its nearest neighbours at the current (last) frame.

Each caller gives its neighbour count (the sample caches keep 20, the model sees the MODEL_NEIGHBOURS nearest
in training and in planning) and its own per-frame speeds (training: `samples.frame_speeds` over the whole timeline; the planner: differences within
its 31-frame window, which the bundled weights have been planned with).
"""
from __future__ import annotations

import math

import numpy as np

FEATURES = ("x", "y", "cos_psi", "sin_psi", "speed", "length", "width", "available")
NEIGHBOUR_RADIUS = 15.0  # metres around the agent at the current frame
MODEL_NEIGHBOURS = 16  # the nearest neighbours the model is trained on (trace.dataset) and planned with


def to_ego(points: np.ndarray, origin: np.ndarray, heading: float) -> np.ndarray:
    """World points (..., 2) in the frame at `origin` facing `heading`."""
    c, s = math.cos(heading), math.sin(heading)
    d = points - origin
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def history_features(points: np.ndarray, headings: np.ndarray, speeds: np.ndarray, available: np.ndarray,
                     extent: np.ndarray, origin: np.ndarray, heading: float) -> np.ndarray:
    """Histories (K, T, 2), (K, T), (K, T), (K, T) bool with extents (K, 2) -> (K, T, 8) FEATURES in the frame
    at origin/heading, zeros where unavailable."""
    xy = to_ego(points, origin, heading)
    psi = headings - heading
    ext = np.broadcast_to(extent[..., None, :], xy.shape)
    feat = np.concatenate([xy, np.cos(psi)[..., None], np.sin(psi)[..., None], speeds[..., None], ext,
                           np.ones(xy.shape[:-1] + (1,))], axis=-1)
    return np.where(available[..., None], feat, 0.0)


def nearest_neighbours(current: np.ndarray, present: np.ndarray, agent: int, count: int,
                       radius: float = NEIGHBOUR_RADIUS) -> np.ndarray:
    """Indices of the `count` nearest others present within `radius` of `agent` at positions (A, 2), nearest
    first (ties in index order)."""
    dist = np.linalg.norm(current - current[agent], axis=1)
    near = np.flatnonzero(present & (dist <= radius) & (np.arange(len(dist)) != agent))
    return near[np.argsort(dist[near], kind="stable")][:count]


def neighbour_features(points: np.ndarray, headings: np.ndarray, speeds: np.ndarray, available: np.ndarray,
                       extent: np.ndarray, agent: int, count: int,
                       radius: float = NEIGHBOUR_RADIUS) -> tuple[np.ndarray, np.ndarray]:
    """The histories (A, T, ...) of `agent`'s nearest neighbours at the last frame as (count, T, 8) features
    in its frame there (zero rows where fewer), and their indices."""
    near = nearest_neighbours(points[:, -1], available[:, -1], agent, count, radius)
    out = np.zeros((count, points.shape[1], len(FEATURES)))
    if len(near):
        out[:len(near)] = history_features(points[near], headings[near], speeds[near], available[near], extent[near],
                                           points[agent, -1], float(headings[agent, -1]))
    return out, near
