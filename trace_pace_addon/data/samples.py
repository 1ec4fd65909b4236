"""Agent-centric training samples (31 history frames, 52 future frames, neighbours within 15 m, map index).

The cache layout is defined in docs/data_format.md; this module is its only writer. A "scene" here is a
common 10 Hz timeline: positions (A, F, 2), headings (A, F), available (A, F) and extent (A, 2).
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from ..progress import Progress, ensure
from . import save_npz
from .features import NEIGHBOUR_RADIUS, history_features, neighbour_features, to_ego

HISTORY, FUTURE = 31, 52  # frames, the current one is the last history frame
MAX_NEIGHBORS = 20  # the caches' neighbour axis (trimmed to what any sample uses)
DEFAULT_STRIDE = 5  # frames between two samples of the same agent (consecutive ones are near-duplicates)
DT = 0.1
ORCA_EXTENT = 0.8  # radius 0.4


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def frame_speeds(positions: np.ndarray, available: np.ndarray, dt: float = DT) -> np.ndarray:
    """(A, F) speed: backward difference, forward difference at a track's first frame, 0 if alone."""
    step = np.zeros(available.shape)
    both = available[:, 1:] & available[:, :-1]
    d = np.linalg.norm(np.diff(positions, axis=1), axis=-1) / dt
    d = np.where(both, d, 0.0)
    back = np.zeros(available.shape, dtype=bool)
    back[:, 1:] = both
    step[:, 1:] = d
    fwd = np.zeros(available.shape)
    fwd[:, :-1] = d
    return np.where(back, step, fwd)


def _valid_starts(available: np.ndarray, stride: int) -> list[np.ndarray]:
    """Per agent, the current frames t0 with the full window t0-30..t0+52 available, every `stride`-th per run."""
    window = HISTORY + FUTURE
    a, f = available.shape
    out = []
    csum = np.concatenate([np.zeros((a, 1), dtype=np.int64), np.cumsum(available, axis=1)], axis=1)
    for i in range(a):
        if f < window:
            out.append(np.zeros(0, dtype=np.int64))
            continue
        full = (csum[i, window:] - csum[i, :-window]) == window  # window starting at s is full
        t0 = np.flatnonzero(full) + HISTORY - 1
        runs = np.split(t0, np.flatnonzero(np.diff(t0) != 1) + 1)
        out.append(np.concatenate([r[::stride] for r in runs]) if t0.size else t0)
    return out


def scene_samples(positions: np.ndarray, headings: np.ndarray, available: np.ndarray, extent: np.ndarray,
                  stride: int = DEFAULT_STRIDE, max_neighbors: int = MAX_NEIGHBORS,
                  radius: float = NEIGHBOUR_RADIUS) -> dict:
    """All samples of one scene timeline as a dict of arrays (neighbour axis padded to max_neighbors)."""
    available = np.asarray(available, dtype=bool)
    positions = np.where(available[..., None], positions, 0.0)
    speed = frame_speeds(positions, available)
    cols = {k: [] for k in ("ego_past", "neigh_past", "neigh_future", "neigh_extent", "future", "current_speed",
                            "extent", "world_from_agent", "agent_index", "t0")}
    for a, starts in enumerate(_valid_starts(available, stride)):
        for t0 in starts:
            hist = slice(t0 - HISTORY + 1, t0 + 1)
            fut = slice(t0 + 1, t0 + FUTURE + 1)
            origin, heading = positions[a, t0], float(headings[a, t0])
            cols["ego_past"].append(history_features(positions[a, hist], headings[a, hist], speed[a, hist],
                                                     available[a, hist], extent[a], origin, heading))
            fxy = to_ego(positions[a, fut], origin, heading)
            cols["future"].append(np.concatenate([fxy, _wrap(headings[a, fut] - heading)[:, None],
                                                  np.ones((FUTURE, 1))], axis=1))
            npast, near = neighbour_features(positions[:, hist], headings[:, hist], speed[:, hist], available[:, hist],
                                             extent, a, max_neighbors, radius)
            m = len(near)
            nfut = np.zeros((max_neighbors, FUTURE, 3))
            next_ = np.zeros((max_neighbors, 2))
            if m:
                fa = available[near][:, fut]
                nfut[:m] = np.where(fa[..., None], np.concatenate(
                    [to_ego(positions[near][:, fut], origin, heading), np.ones(fa.shape + (1,))], axis=-1), 0.0)
                next_[:m] = extent[near]
            cols["neigh_past"].append(npast)
            cols["neigh_future"].append(nfut)
            cols["neigh_extent"].append(next_)
            cols["current_speed"].append(speed[a, t0])
            cols["extent"].append(extent[a])
            cols["world_from_agent"].append([origin[0], origin[1], heading])
            cols["agent_index"].append(a)
            cols["t0"].append(t0)
    shapes = {"ego_past": (HISTORY, 8), "neigh_past": (max_neighbors, HISTORY, 8),
              "neigh_future": (max_neighbors, FUTURE, 3), "neigh_extent": (max_neighbors, 2),
              "future": (FUTURE, 4), "extent": (2,), "world_from_agent": (3,)}
    return {k: np.array(v).reshape((len(v),) + shapes.get(k, ())) for k, v in cols.items()}


def extract_samples(scenes: list[dict], dataset: str, out_path: str | Path, rasters: Optional[np.ndarray] = None,
                    raster_meta: Optional[np.ndarray] = None, stride: int = DEFAULT_STRIDE,
                    progress: Optional[Progress] = None) -> Path:
    """Write one sample cache. Each scene dict has positions, headings, available, extent, name, index and
    raster_index (-1 = no map); `rasters` (G, 2, H, W) uint8 and `raster_meta` (G, 3) back raster_index."""
    progress = ensure(progress)
    parts = []
    for k, scene in enumerate(scenes):
        s = scene_samples(scene["positions"], scene["headings"], scene["available"], scene["extent"], stride)
        n = len(s["t0"])
        s["scene_index"] = np.full(n, scene["index"], dtype=np.int64)
        s["raster_index"] = np.full(n, scene.get("raster_index", -1), dtype=np.int64)
        parts.append(s)
        progress.report((k + 1) / len(scenes), f"{dataset}: scene {k + 1}/{len(scenes)}")
    out = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    used = int(max([0] + [(np.abs(p["neigh_past"]).sum(axis=(2, 3)) > 0).sum(axis=1).max(initial=0) for p in parts]))
    m = max(used, 1)  # trim the neighbour axis to what any sample uses
    for key in ("neigh_past", "neigh_future", "neigh_extent"):
        out[key] = out[key][:, :m]
    f32 = ("ego_past", "neigh_past", "neigh_future", "neigh_extent", "future", "current_speed", "extent")
    for key in f32:
        out[key] = out[key].astype(np.float32)
    out["world_from_agent"] = out["world_from_agent"].astype(np.float64)
    out["agent_index"] = out["agent_index"].astype(np.int64)
    out["t0"] = out["t0"].astype(np.int64)
    out["rasters"] = rasters if rasters is not None else np.zeros((0, 2, 1, 1), dtype=np.uint8)
    out["raster_meta"] = raster_meta if raster_meta is not None else np.zeros((0, 3))
    out["dataset"] = np.array(dataset)
    out["scene_names"] = np.array([str(s["name"]) for s in scenes])
    out["dt"] = np.float64(DT)
    return save_npz(out_path, out)


def orca_timelines(scenes: list[dict]) -> list[dict]:
    """ORCA scenes (orca_gen.load_scenes) as sample timelines: every agent present in every frame."""
    out = []
    for s in scenes:
        a, f = s["positions"].shape[:2]
        out.append({"positions": s["positions"].astype(np.float64), "headings": s["headings"].astype(np.float64),
                    "available": np.ones((a, f), dtype=bool), "extent": np.full((a, 2), ORCA_EXTENT),
                    "name": f"{s['kind']}_{s['scene_id']}", "index": s["scene_id"]})
    return out


def orca_rasters(scenes: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """World rasters (G, 2, H, W) uint8 + meta (G, 3) of ORCA-Maps scenes, via maps.WorldRaster."""
    from ..maps import WorldRaster

    rasters, metas = [], []
    for s in scenes:
        r = WorldRaster.from_polygons([np.asarray(o, dtype=np.float64) for o in s["obstacles"]], [], s["bounds"])
        rasters.append(r.data)
        metas.append(np.asarray(r.meta, dtype=np.float64))
    return np.stack(rasters), np.stack(metas)


def extract_orca(source_dir: str | Path, out_prefix: str | Path, stride: int = DEFAULT_STRIDE,
                 progress: Optional[Progress] = None) -> list[Path]:
    """Sample caches `<out_prefix>_{train,val,test}.npz` from an ORCA output folder."""
    from .orca_gen import SPLITS, load_scenes

    progress = ensure(progress)
    out_prefix = Path(out_prefix)
    paths = []
    splits = [s for s in SPLITS if (Path(source_dir) / f"scenes_{s}.npz").is_file()]
    if not splits:
        raise FileNotFoundError(f"no scenes_<split>.npz in {source_dir}")
    for k, split in enumerate(splits):
        scenes = load_scenes(Path(source_dir) / f"scenes_{split}.npz")
        timelines = orca_timelines(scenes)
        rasters = meta = None
        if scenes and scenes[0]["kind"] == "maps":
            rasters, meta = orca_rasters(scenes)
            for g, t in enumerate(timelines):
                t["raster_index"] = g
        name = out_prefix.name.removeprefix("samples_")
        paths.append(extract_samples(timelines, f"{name}_{split}", out_prefix.with_name(f"{out_prefix.name}_{split}.npz"),
                                     rasters, meta, stride, progress.sub(k / len(splits), (k + 1) / len(splits))))
    return paths


def eth_ucy_timelines(files: dict) -> list[dict]:
    """{file stem: tracks at 10 Hz} (eth_ucy.leave_one_out_split) as dense per-file timelines."""
    from .eth_ucy import EXTENT, headings

    out = []
    for index, (stem, tracks) in enumerate(sorted(files.items())):
        keys = sorted(tracks)
        lo = min(int(tracks[k][0][0]) for k in keys)
        hi = max(int(tracks[k][0][-1]) for k in keys)
        pos = np.zeros((len(keys), hi - lo + 1, 2))
        head = np.zeros((len(keys), hi - lo + 1))
        avail = np.zeros((len(keys), hi - lo + 1), dtype=bool)
        for i, key in enumerate(keys):
            frames, p = tracks[key]
            pos[i, frames - lo] = p
            head[i, frames - lo] = headings(p)
            avail[i, frames - lo] = True
        out.append({"positions": pos, "headings": head, "available": avail,
                    "extent": np.full((len(keys), 2), EXTENT), "name": stem, "index": index, "frame_offset": lo})
    return out


def extract_eth_ucy(held_out: str, out_prefix: str | Path, root: Optional[str | Path] = None,
                    stride: int = DEFAULT_STRIDE, progress: Optional[Progress] = None) -> list[Path]:
    """Sample caches `<out_prefix>_{train,val,test}.npz` for one ETH/UCY leave-one-out split (no maps)."""
    from .eth_ucy import leave_one_out_split

    progress = ensure(progress)
    out_prefix = Path(out_prefix)
    name = out_prefix.name.removeprefix("samples_")
    paths = []
    for k, (split, files) in enumerate(zip(("train", "val", "test"), leave_one_out_split(root, held_out))):
        paths.append(extract_samples(eth_ucy_timelines(files), f"{name}_{split}",
                                     out_prefix.with_name(f"{out_prefix.name}_{split}.npz"), stride=stride,
                                     progress=progress.sub(k / 3, (k + 1) / 3)))
    return paths
