"""The metrics every evaluation shares, as TRACE's paper and official code define them (numpy; shapely for polygons).

Trajectories are `positions (N, T, 2)` in world metres sampled every `dt` seconds; headings (N, T) in
radians (0 = +X, counter-clockwise). `valid (N, T)` masks, where accepted, mark frames that exist.

Realism features (`realism_features`), as the reference note and the official code (Comfort metric)
compute them, read literally:
  * downsample to 0.5 s (every ceil(0.5/dt)-th frame), velocity v_k = (p_{k+1} - p_k) / 0.5, speed |v_k|;
  * acceleration a_k = (v_{k+1} - v_k) / 0.5; "longitudinal" = |a_k| cos(psi_k), "lateral" =
    |a_k| sin(psi_k), where psi_k is the agent's WORLD heading at downsampled frame k (not the angle
    between a and v: the official code multiplies the acceleration magnitude by the cosine/sine of the
    world yaw). Without given headings, psi_k = atan2(v_k), the heading TRACE's data uses;
  * jerk_k = (|a_{k+1}| - |a_k|) / 0.5 (rate of change of the acceleration magnitude).
Histograms keep the signs (ranges [-1, 1]); `mean_abs_acceleration` takes absolute values (Table 2).
"""
from __future__ import annotations

import math
from typing import Optional

import numpy as np

REALISM_DT = 0.5
REALISM_BINS = 40
REALISM_RANGES = {"speed": (0.0, 2.0), "lon_acc": (-1.0, 1.0), "lat_acc": (-1.0, 1.0), "jerk": (-1.0, 1.0)}


# ---------------------------------------------------------------- collisions


TOUCH_TOLERANCE = 0.01  # m: discs this close count as touching, not colliding (ORCA's data touches at float32 precision)


def agent_collision_rate(positions: np.ndarray, radii, valid: Optional[np.ndarray] = None,
                         tolerance: float = 0.0) -> float:
    """Fraction of agents whose disk ever overlaps another agent's disk at the same time step.

    Overlap means centre distance < r_i + r_j - `tolerance` (the paper's scoring: TOUCH_TOLERANCE).
    `radii` is a number or (N,). With `valid`, only frames where both agents exist count, and the
    fraction is over agents with at least one valid frame.
    """
    p = np.asarray(positions, dtype=np.float64)
    n, t = p.shape[:2]
    r = np.broadcast_to(np.asarray(radii, dtype=np.float64), (n,))
    valid = np.ones((n, t), dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    present = valid.any(axis=1)
    if not present.any():
        return float("nan")
    collided = np.zeros(n, dtype=bool)
    threshold = r[:, None] + r[None, :] - tolerance
    off_diagonal = ~np.eye(n, dtype=bool)
    for k in range(t):  # one (N, N) distance matrix per frame keeps memory flat for long clips
        d = np.linalg.norm(p[:, None, k] - p[None, :, k], axis=-1)
        both = valid[:, None, k] & valid[None, :, k] & off_diagonal
        collided |= ((d < threshold) & both).any(axis=1)
    return float(collided[present].mean())


def obstacle_disk_collision_rate(positions: np.ndarray, radii, obstacles, valid: Optional[np.ndarray] = None,
                                 tolerance: float = TOUCH_TOLERANCE) -> float:
    """Fraction of (agent, frame) pairs whose disk overlaps an obstacle polygon (the paper's definition).

    Overlap means the centre lies closer than radius - `tolerance` to the union of `obstacles`
    ((V, 2) polygons, world metres), inside one included. No obstacles: 0.
    """
    import shapely
    from shapely.geometry import Polygon
    from shapely.ops import unary_union

    p = np.asarray(positions, dtype=np.float64)
    n, t = p.shape[:2]
    if not len(obstacles):
        hit = np.zeros((n, t), dtype=bool)
    else:
        blocked = unary_union([Polygon(np.asarray(o, dtype=np.float64)) for o in obstacles])
        d = shapely.distance(blocked, shapely.points(p.reshape(-1, 2))).reshape(n, t)
        r = np.broadcast_to(np.asarray(radii, dtype=np.float64), (n,))
        hit = d < (r - tolerance)[:, None]
    if valid is not None:
        hit = hit[np.asarray(valid, dtype=bool)]
    return float(hit.mean()) if hit.size else float("nan")


def obstacle_collision_rate(positions: np.ndarray, headings: np.ndarray, raster, length: float,
                            width: float, valid: Optional[np.ndarray] = None) -> float:
    """Fraction of (agent, frame) pairs whose 10 x 10 footprint points are not all walkable (the old box score).

    `raster` is a maps.WorldRaster; the footprint box is `length` along the heading by `width` across. The
    box's corners reach 0.57 m from the centre of a 0.8 m agent, so ORCA's own collision-free data scores
    about 0.1 here; obstacle_disk_collision_rate is the paper's definition.
    """
    from .maps import footprint_points

    pts = footprint_points(positions, headings, length, width)  # (N, T, 100, 2)
    off = ~raster.is_walkable(pts).all(axis=-1)
    if valid is not None:
        off = off[np.asarray(valid, dtype=bool)]
    return float(off.mean()) if off.size else float("nan")


# ---------------------------------------------------------------- waypoints


def waypoint_error(positions: np.ndarray, targets: np.ndarray, mask: Optional[np.ndarray] = None) -> np.ndarray:
    """Per agent, the minimum distance (m) from its trajectory to its target: (N, T, 2), (N, 2) -> (N,).

    `mask (N, T)` limits the frames considered; an agent with none gets NaN.
    """
    d = np.linalg.norm(np.asarray(positions, float) - np.asarray(targets, float)[:, None], axis=-1)
    if mask is not None:
        d = np.where(np.asarray(mask, dtype=bool), d, np.inf)
    out = d.min(axis=1)
    return np.where(np.isinf(out), np.nan, out)


def waypoint_error_at(positions: np.ndarray, targets: np.ndarray, t_index) -> np.ndarray:
    """Per agent, the distance to its target at frame `t_index` (one int, or (N,) ints) -> (N,)."""
    p = np.asarray(positions, dtype=np.float64)
    idx = np.broadcast_to(np.asarray(t_index, dtype=np.int64), (p.shape[0],))
    at = p[np.arange(p.shape[0]), idx]
    return np.linalg.norm(at - np.asarray(targets, float), axis=-1)


# ---------------------------------------------------------------- realism


def _kinematics(positions: np.ndarray, dt: float, headings: Optional[np.ndarray]):
    """Downsampled speed (N, K-1), |a| (N, K-2), psi (N, K-2) at 0.5 s, as in the module docstring."""
    stride = int(math.ceil(REALISM_DT / dt - 1e-9))
    p = np.asarray(positions, dtype=np.float64)[:, ::stride]
    v = np.diff(p, axis=1) / REALISM_DT
    speed = np.linalg.norm(v, axis=-1)
    acc = np.linalg.norm(np.diff(v, axis=1), axis=-1) / REALISM_DT
    if headings is None:
        psi = np.arctan2(v[..., 1], v[..., 0])
    else:
        psi = np.asarray(headings, dtype=np.float64)[:, ::stride]
    return speed, acc, psi[:, :acc.shape[1]]


def realism_features(positions: np.ndarray, dt: float, headings: Optional[np.ndarray] = None) -> dict:
    """Pooled 1-D samples: dict(speed=, lon_acc=, lat_acc=, jerk=) from (N, T, 2) positions at `dt`."""
    speed, acc, psi = _kinematics(positions, dt, headings)
    jerk = np.diff(acc, axis=1) / REALISM_DT
    feats = dict(speed=speed, lon_acc=acc * np.cos(psi), lat_acc=acc * np.sin(psi), jerk=jerk)
    return {k: v[np.isfinite(v)].reshape(-1) for k, v in feats.items()}


def histogram(values: np.ndarray, range: tuple[float, float], bins: int = REALISM_BINS):
    """Normalised histogram of `values` inside `range` (outside values dropped) -> (hist (bins,), edges)."""
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    lo, hi = range
    values = values[(values >= lo) & (values <= hi)]
    counts, edges = np.histogram(values, bins=bins, range=(lo, hi))
    total = counts.sum()
    return (counts / total if total else counts.astype(np.float64)), edges


def emd_1d(hist_a: np.ndarray, hist_b: np.ndarray, edges: np.ndarray) -> float:
    """Earth mover's distance between two normalised histograms on the same bins.

    Ground distance |b_i - b_j| between upper bin edges; in 1-D that is sum_i |CDF_a - CDF_b| * width_i.
    An empty histogram (all values out of range) gives NaN.
    """
    hist_a, hist_b = np.asarray(hist_a, float), np.asarray(hist_b, float)
    if hist_a.sum() == 0 or hist_b.sum() == 0:
        return float("nan")
    upper = np.asarray(edges, float)[1:]
    gaps = np.diff(upper)  # distance from each upper edge to the next
    cdf_gap = np.abs(np.cumsum(hist_a) - np.cumsum(hist_b))[:-1]
    return float(np.sum(cdf_gap * gaps))


def realism_emd(pred_positions: np.ndarray, gt_positions: np.ndarray, dt: float,
                pred_headings: Optional[np.ndarray] = None, gt_headings: Optional[np.ndarray] = None,
                gt_dt: Optional[float] = None) -> dict:
    """EMD between predicted and ground-truth feature histograms: dict(speed=, lon_acc=, lat_acc=, jerk=).

    40 bins over [0, 2] m/s and [-1, 1] for the rest, pooled over all agents. `gt_dt` defaults to `dt`.
    """
    pred = realism_features(pred_positions, dt, pred_headings)
    gt = realism_features(gt_positions, dt if gt_dt is None else gt_dt, gt_headings)
    out = {}
    for key, rng in REALISM_RANGES.items():
        ha, edges = histogram(pred[key], rng)
        hb, _ = histogram(gt[key], rng)
        out[key] = emd_1d(ha, hb, edges)
    return out


def mean_abs_acceleration(positions: np.ndarray, dt: float, headings: Optional[np.ndarray] = None,
                          per_agent: bool = False):
    """Table 2's mean |longitudinal| and |lateral| acceleration (m/s^2): per trajectory, then over agents.

    Returns (lon, lat) floats, or (N,) arrays with `per_agent=True` (NaN for a trajectory too short).
    """
    _, acc, psi = _kinematics(positions, dt, headings)
    lon, lat = np.abs(acc * np.cos(psi)), np.abs(acc * np.sin(psi))
    if lon.shape[1] == 0:
        lon_a = lat_a = np.full(lon.shape[0], np.nan)
    else:
        lon_a, lat_a = np.nanmean(lon, axis=1), np.nanmean(lat, axis=1)
    if per_agent:
        return lon_a, lat_a
    return float(np.nanmean(lon_a)), float(np.nanmean(lat_a))
