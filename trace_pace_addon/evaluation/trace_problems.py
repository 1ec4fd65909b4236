"""TRACE's evaluation problems and their scoring, shared by Table 1 (`trace.py`) and Table 2 (`trace_real.py`).

A planning problem (`EvalScene`) = the samples of one source scene at one frame of a sample cache, planned
jointly; `run_row` samples every problem with one guidance setting, `score` measures the chosen plans.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from .. import maps, metrics
from ..progress import Progress
from ..trace import guidance as G
from ..trace.sampler import Context, SamplerOptions, sample

EVAL_STEPS = 50  # score the first 5 s of each 5.2 s plan
WAYPOINT_STEP = 39  # ground-truth position at 4 s (future index 39 = t0 + 4.0 s)
SOCIAL_BUFFER = 0.2


@dataclass(frozen=True, kw_only=True)
class SamplingOptions:
    """How TRACE samples every problem of an evaluation (the `eval trace` flags of the same names)."""
    weights: Optional[str] = None  # TRACE weights file; None = the bundled model
    samples: int = 20
    steps: int = 10  # denoising steps (100 = faithful)
    guidance_grad: str = "denoiser"  # clean guidance gradient through the denoiser (reference) or "x0"
    guidance_weights: Optional[str] = None  # overrides, "name=value,..."
    selection: str = "scene"  # coupled losses: one sample index per scene (reference) or "joint"
    scenes: int = 100  # at most this many problems (per split)
    seed: int = 0

    def sampler(self, w: float) -> SamplerOptions:
        """Sampler options of the guided rows."""
        return SamplerOptions(samples=self.samples, steps=self.steps, w=w,
                              through_denoiser=self.guidance_grad == "denoiser", selection=self.selection)


@dataclass
class EvalScene:
    ctx: Context
    raster: Optional[maps.WorldRaster]
    gt: np.ndarray  # (N, 53, 2) world, current position first
    gt_headings: np.ndarray  # (N, 53)
    extent: np.ndarray  # (N, 2)
    scene_index: int
    obstacles: Optional[list] = None  # the source scene's obstacle polygons (with_obstacles), for disk collisions


def load_eval_scenes(cache: Path, max_scenes: Optional[int], max_agents: Optional[int] = None,
                     frame_stride: Optional[int] = None) -> list[EvalScene]:
    """Joint planning problems: the samples of one source scene at one frame. Without `frame_stride`, only
    each scene's earliest sample frame (ORCA: t0 = 3 s); with it, every frame_stride-th frame (long
    ETH/UCY recordings), spread evenly over the cache when `max_scenes` caps the count."""
    d = _read_cache(cache)
    problems = []
    for s in np.unique(d["scene_index"]):
        in_scene = np.nonzero(d["scene_index"] == s)[0]
        frames = np.unique(d["t0"][in_scene])
        frames = frames[:1] if frame_stride is None else frames[(frames - frames[0]) % frame_stride == 0]
        problems += [in_scene[d["t0"][in_scene] == f] for f in frames]
    if max_scenes is not None and len(problems) > max_scenes:
        problems = [problems[i] for i in np.linspace(0, len(problems) - 1, max_scenes).round().astype(int)]
    return [_problem(d, rows[:max_agents]) for rows in problems]


def with_obstacles(scenes: list[EvalScene], scene_file: Path) -> list[EvalScene]:
    """The problems with their source scenes' obstacle polygons (an ORCA `scenes_<split>.npz`)."""
    from ..data.orca_gen import load_scenes
    by_id = {s["scene_id"]: s["obstacles"] for s in load_scenes(scene_file)}
    return [replace(sc, obstacles=by_id[sc.scene_index]) for sc in scenes]


def load_forecast_batches(cache: Path, max_agents: Optional[int], chunk: int = 100) -> list[EvalScene]:
    """Every test sample (at most `max_agents`, spread evenly) for per-agent forecasting, in chunks of
    `chunk` samples per sampler call; without guidance each agent is sampled on its own context."""
    d = _read_cache(cache)
    n = len(d["t0"])
    rows = np.arange(n) if max_agents is None or n <= max_agents else np.linspace(0, n - 1, max_agents).round().astype(int)
    return [_problem(d, rows[i:i + chunk]) for i in range(0, len(rows), chunk)]


def _read_cache(cache: Path) -> dict:
    with np.load(cache, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    d["rasters_t"] = torch.from_numpy(d["rasters"]) if d["rasters"].shape[0] else None
    return d


def _problem(d: dict, rows: np.ndarray) -> EvalScene:
    w = d["world_from_agent"][rows]
    ri = d["raster_index"][rows]
    rasters = d["rasters_t"]
    if rasters is not None and ri[0] >= 0:
        crops = maps.crop_batch_torch(rasters, torch.from_numpy(d["raster_meta"]), torch.from_numpy(ri),
                                      torch.from_numpy(w[:, :2]), torch.from_numpy(w[:, 2]))
        meta = d["raster_meta"][ri[0]]
        raster = maps.WorldRaster(meta[:2], meta[2], d["rasters"][ri[0]])
    else:
        crops, raster = torch.full((len(rows), 2, maps.CROP_SIZE, maps.CROP_SIZE), 0.5), None
    fut = d["future"][rows]
    c, si = np.cos(w[:, 2])[:, None], np.sin(w[:, 2])[:, None]
    gx = w[:, :1] + c * fut[..., 0] - si * fut[..., 1]
    gy = w[:, 1:2] + si * fut[..., 0] + c * fut[..., 1]
    gt = np.concatenate([w[:, None, :2], np.stack([gx, gy], -1)], 1)
    gt_head = np.concatenate([w[:, 2:3], fut[..., 2] + w[:, 2:3]], 1)
    ctx = Context(ego_past=torch.from_numpy(d["ego_past"][rows]), neigh_past=torch.from_numpy(d["neigh_past"][rows]),
                  raster=crops, speed0=torch.from_numpy(d["current_speed"][rows]),
                  world_from_agent=torch.from_numpy(w.astype(np.float32)))
    return EvalScene(ctx, raster, gt, gt_head, d["extent"][rows], int(d["scene_index"][rows[0]]))


def guidance_weights(overrides: Optional[str], steps: int = G.REFERENCE_STEPS) -> dict:
    """The guidance weights of a `steps`-step sampler (guidance.weights_for_steps), with 'name=value,...'
    overrides (e.g. obstacle_avoidance=30)."""
    weights = G.weights_for_steps(steps)
    for item in filter(None, (overrides or "").split(",")):
        name, _, value = item.partition("=")
        if name.strip() not in weights:
            raise ValueError(f"--guidance-weights: unknown objective {name.strip()!r} (one of {', '.join(weights)})")
        weights[name.strip()] = float(value)
    return weights


def objectives_for(scene: EvalScene, kinds: set[str], targets: Optional[np.ndarray], weights: dict,
                   generator: torch.Generator) -> list[G.Objective]:
    objs = []
    if "waypoint" in kinds:
        goal = torch.tensor(targets, dtype=torch.float32)
        objs.append(G.Objective("waypoint", weights["waypoint"], lambda p: G.waypoint_any_time(p.positions, goal)))
    if "agent" in kinds and len(scene.gt) > 1:
        radii = torch.tensor(scene.extent[:, 1] / 2, dtype=torch.float32)
        objs.append(G.agent_avoidance(weights["agent_avoidance"], radii, SOCIAL_BUFFER))
    if "obstacle" in kinds and scene.raster is not None:
        length = torch.tensor(scene.extent[:, 0], dtype=torch.float32)
        width = torch.tensor(scene.extent[:, 1], dtype=torch.float32)
        walkable = G.WalkableMap(scene.raster)
        objs.append(G.Objective("obstacle_avoidance", weights["obstacle_avoidance"],
                                lambda p: G.obstacle_collision(p.positions, p.headings, length, width, walkable)))
    if "groups" in kinds:
        groups = G.default_groups(scene.gt[:, 0], scene.gt_headings[:, 0])
        if groups:
            objs.append(G.Objective("social_groups", weights["social_groups"],
                                    lambda p: G.social_groups(p.positions, groups, generator)))
    return objs


@dataclass
class RowResult:
    positions: list  # per scene (N, 51, 2) chosen plans incl. the current position
    headings: list
    samples: list  # per scene (N, S, 53, 2) all samples incl. the current position


def run_row(model, schedule, scenes: list[EvalScene], kinds: set[str], mode: str, options: SamplerOptions,
            weights: dict, seed: int, progress: Progress, targets_fn=None) -> RowResult:
    out = RowResult([], [], [])
    for k, sc in enumerate(scenes):
        targets = targets_fn(sc, k) if targets_fn else sc.gt[:, WAYPOINT_STEP + 1]
        gen = torch.Generator().manual_seed(seed + k)
        objs = objectives_for(sc, kinds, targets, weights, gen)
        opts = replace(options, mode=mode)
        r = sample(model, schedule, sc.ctx, objs, opts, seed=seed + k, progress=progress.sub(k / len(scenes), (k + 1) / len(scenes)))
        pos, head = r.best()
        start = sc.gt[:, :1]
        out.positions.append(np.concatenate([start, pos], 1)[:, :EVAL_STEPS + 1])
        out.headings.append(np.concatenate([sc.gt_headings[:, :1], head], 1)[:, :EVAL_STEPS + 1])
        out.samples.append(np.concatenate([np.repeat(start[:, None], r.positions.shape[1], 1), r.positions], 2))
    return out


def score(scenes: list[EvalScene], positions: list, headings: list, kinds: set[str], targets: Optional[list] = None) -> dict:
    """Guidance error (waypoint: min distance to the target over the 5 s), collision rates, realism EMD.

    Collisions as the paper scores them: `obstacle_disk` = fraction of (agent, frame) pairs whose disk
    (radius = half the width) overlaps an obstacle polygon (NaN for problems without `obstacles`);
    `agent_disk` = fraction of agents whose disks overlap, both with metrics.TOUCH_TOLERANCE. The old scores
    beside them for one release: `obstacle` = the 10 x 10 footprint box on the raster, `agent` = disks
    without the tolerance.
    """
    wp, agents = [], 0
    box, disk = _Rate(), _Rate()
    agent_hits = agent_disk_hits = 0.0
    for k, (sc, p, h) in enumerate(zip(scenes, positions, headings)):
        tgt = targets[k] if targets is not None else sc.gt[:, WAYPOINT_STEP + 1]
        wp.append(metrics.waypoint_error(p, tgt))
        moved, frames = p[:, 1:], p[:, 1:].shape[0] * p[:, 1:].shape[1]
        radii = sc.extent[:, 1] / 2
        if sc.raster is not None:
            box.add(metrics.obstacle_collision_rate(moved, h[:, 1:], sc.raster, float(sc.extent[0, 0]),
                                                    float(sc.extent[0, 1])), frames)
        if sc.obstacles is not None:
            disk.add(metrics.obstacle_disk_collision_rate(moved, radii, sc.obstacles), frames)
        if len(p) > 1:
            agent_hits += metrics.agent_collision_rate(p, radii) * len(p)
            agent_disk_hits += metrics.agent_collision_rate(p, radii, tolerance=metrics.TOUCH_TOLERANCE) * len(p)
        agents += len(p)
    gt = np.concatenate([sc.gt[:, :EVAL_STEPS + 1] for sc in scenes])
    gt_h = np.concatenate([sc.gt_headings[:, :EVAL_STEPS + 1] for sc in scenes])
    emd = metrics.realism_emd(np.concatenate(positions), gt, 0.1, np.concatenate(headings), gt_h)
    return {"guide_err": float(np.mean(np.concatenate(wp))) if "waypoint" in kinds else float("nan"),
            "obstacle_disk": disk.value(), "obstacle": box.value(),
            "agent_disk": agent_disk_hits / agents, "agent": agent_hits / agents,
            "emd_speed": emd["speed"], "emd_lon": emd["lon_acc"], "emd_lat": emd["lat_acc"]}


class _Rate:
    """A frame-weighted mean of per-problem rates."""

    def __init__(self):
        self.hits, self.total = 0.0, 0

    def add(self, rate: float, frames: int) -> None:
        self.hits += rate * frames
        self.total += frames

    def value(self) -> float:
        return self.hits / self.total if self.total else float("nan")
