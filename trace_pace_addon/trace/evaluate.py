"""`python -m trace_pace_addon eval trace --table orca|real`: TRACE against the paper's Tables 1 and 2.

Table 1 (`orca`): held-out ORCA-Maps test scenes, every agent of a scene planned jointly from its first
frame with a full history (t0 = 3 s), 20 samples, one open-loop plan scored over its first 5 s. Rows:
no guidance / obstacle / agent / waypoint (the ground-truth position at 4 s, any-time loss) / all three,
for TRACE (clean guidance + filtering), TRACE-Filter (filtering only) and TRACE-Noisy, plus ORCA (RVO2
given the same waypoint as its goal). Realism: EMD of speed and longitudinal / lateral acceleration
histograms against the ground-truth test futures.

Table 2 analog (`real`): ETH/UCY leave-one-out test splits, best-of-20 minADE / minFDE over 5.2 s
against constant velocity, for w = 0 and w = -0.5, plus waypoint / perturbed-waypoint / social-group
guidance errors. Results go to docs/results/trace_<table>.md with the command that made them.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from .. import maps, metrics
from ..progress import Progress, terminal_progress
from . import guidance as G
from .diffusion import Schedule
from .config import TraceConfig
from .planner import DEFAULT_WEIGHTS_FILE, load_model
from .sampler import Context, SamplerOptions, sample

REPO = Path(__file__).resolve().parents[2]
EVAL_STEPS = 50  # score the first 5 s of each 5.2 s plan
WAYPOINT_STEP = 39  # ground-truth position at 4 s (future index 39 = t0 + 4.0 s)
SOCIAL_BUFFER = 0.2
ETH_UCY = ("eth", "hotel", "univ", "zara1", "zara2")
REAL_FRAME_STRIDE = 20  # ETH/UCY: a planning problem every 2 s of each recording


@dataclass
class EvalScene:
    ctx: Context
    raster: Optional[maps.WorldRaster]
    gt: np.ndarray  # (N, 53, 2) world, current position first
    gt_headings: np.ndarray  # (N, 53)
    extent: np.ndarray  # (N, 2)
    scene_index: int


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
    """Guidance error (waypoint: min distance to the target over the 5 s), collision rates, realism EMD."""
    wp, obs_frames, obs_total, agent_hits, agents = [], 0.0, 0, 0.0, 0
    for k, (sc, p, h) in enumerate(zip(scenes, positions, headings)):
        tgt = targets[k] if targets is not None else sc.gt[:, WAYPOINT_STEP + 1]
        wp.append(metrics.waypoint_error(p, tgt))
        if sc.raster is not None:
            rate = metrics.obstacle_collision_rate(p[:, 1:], h[:, 1:], sc.raster, float(sc.extent[0, 0]), float(sc.extent[0, 1]))
            obs_frames += rate * p[:, 1:].shape[0] * p[:, 1:].shape[1]
            obs_total += p[:, 1:].shape[0] * p[:, 1:].shape[1]
        if len(p) > 1:
            agent_hits += metrics.agent_collision_rate(p, sc.extent[:, 1] / 2) * len(p)
        agents += len(p)
    gt = np.concatenate([sc.gt[:, :EVAL_STEPS + 1] for sc in scenes])
    gt_h = np.concatenate([sc.gt_headings[:, :EVAL_STEPS + 1] for sc in scenes])
    emd = metrics.realism_emd(np.concatenate(positions), gt, 0.1, np.concatenate(headings), gt_h)
    return {"guide_err": float(np.mean(np.concatenate(wp))) if "waypoint" in kinds else float("nan"),
            "obstacle": obs_frames / obs_total if obs_total else float("nan"),
            "agent": agent_hits / agents, "emd_speed": emd["speed"], "emd_lon": emd["lon_acc"], "emd_lat": emd["lat_acc"]}


# ---------------------------------------------------------------- ORCA baseline


def orca_row(scenes: list[EvalScene], scene_file: Path, progress: Progress) -> tuple[list, list, int]:
    """RVO2 from each test scene's state at t0, the 4 s ground-truth position as every agent's goal."""
    from ..data.orca_gen import load_scenes
    from ..orca import plan_orca
    from ..scene import CrowdScene, SceneError

    by_id = {s["scene_id"]: s for s in load_scenes(scene_file)}
    positions, headings, skipped = [], [], 0
    for k, sc in enumerate(scenes):
        src = by_id[sc.scene_index]
        agents = []
        for i in range(len(sc.gt)):
            j = int(np.argmin(np.linalg.norm(src["positions"][:, 30] - sc.gt[i, 0], axis=-1)))  # same agent
            past = src["positions"][j, :31].astype(float).tolist()
            agents.append({"id": f"a{i}", "position": past[-1], "heading": float(sc.gt_headings[i, 0]),
                           "speed": float(src["pref_speeds"][j]), "past": past,
                           "waypoints": [{"position": sc.gt[i, WAYPOINT_STEP + 1].tolist()}],
                           "body": {"radius": float(src["radii"][j])}})
        try:
            scene = CrowdScene.from_dict({"version": 1, "duration": 5.2, "agents": agents,
                                          "obstacles": [{"polygon": o.tolist()} for o in src["obstacles"]]})
            p, h = plan_orca(scene)
        except SceneError:  # ORCA's own data can start with slightly overlapping agents
            p, h = sc.gt.copy(), sc.gt_headings.copy()
            skipped += 1
        positions.append(p[:, :EVAL_STEPS + 1])
        headings.append(h[:, :EVAL_STEPS + 1])
        progress.report((k + 1) / len(scenes), "ORCA baseline")
    return positions, headings, skipped


# ---------------------------------------------------------------- tables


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


def fmt(v: float, digits: int = 3) -> str:
    return "-" if v != v else f"{v:.{digits}f}"


def guided_options(args, w: float) -> SamplerOptions:
    """Sampler options of the guided rows, from the command line."""
    return SamplerOptions(samples=args.samples, steps=args.steps, w=w, through_denoiser=args.guidance_grad == "denoiser",
                          selection=args.selection)


def table_orca(args, progress: Progress) -> str:
    model, cfg = load_model(args.weights)
    schedule = Schedule.from_config(cfg.diffusion, args.steps)
    scenes = load_eval_scenes(Path(args.cache), args.scenes)
    weights = guidance_weights(args.guidance_weights, args.steps)
    opts = guided_options(args, args.w)
    guidance_rows = [("none", set()), ("obstacle", {"obstacle"}), ("agent", {"agent"}), ("waypoint", {"waypoint"}),
                     ("all three", {"obstacle", "agent", "waypoint"})]
    methods = [("TRACE", "clean"), ("TRACE-Filter", "filter"), ("TRACE-Noisy", "noisy")]
    jobs = [("TRACE", "none", "none", set())] + [(m, mode, g, kinds) for g, kinds in guidance_rows[1:] for m, mode in methods]
    if args.rows:
        wanted = {r.strip() for r in args.rows.split(",")}
        jobs = [j for j in jobs if j[2].split()[0] in wanted]
    rows, timings = [], []
    for j, (method, mode, gname, kinds) in enumerate(jobs):
        t0 = time.perf_counter()
        r = run_row(model, schedule, scenes, kinds, mode, opts, weights, args.seed, progress.sub(j / (len(jobs) + 1), (j + 1) / (len(jobs) + 1)))
        timings.append(time.perf_counter() - t0)
        rows.append((method, gname, score(scenes, r.positions, r.headings, kinds)))
        print(f"{method:13s} {gname:10s} " + " ".join(f"{k}={fmt(v)}" for k, v in rows[-1][2].items()), flush=True)
    skipped = 0
    if not args.no_orca:
        p, h, skipped = orca_row(scenes, Path(args.orca_scenes), progress.sub(len(jobs) / (len(jobs) + 1), 1.0))
        rows.append(("ORCA", "waypoint (goal)", score(scenes, p, h, {"waypoint"})))
        print("ORCA          " + " ".join(f"{k}={fmt(v)}" for k, v in rows[-1][2].items()), flush=True)
    gt_pos = [s.gt[:, :EVAL_STEPS + 1] for s in scenes]
    rows.append(("ground truth", "-", score(scenes, gt_pos, [s.gt_headings[:, :EVAL_STEPS + 1] for s in scenes], {"waypoint"})))
    agents = sum(len(s.gt) for s in scenes)
    lines = [f"# TRACE on ORCA-Maps (Table 1 analog)", "",
             f"{len(scenes)} held-out ORCA-Maps scenes of `{Path(args.cache).name}` ({agents} agents), {args.samples} samples, "
             f"{args.steps} denoising steps, w = {args.w}, clean-guidance gradient through "
             f"{'the denoiser' if args.guidance_grad == 'denoiser' else 'x0 only'}, sample selection with coupled losses: "
             f"{'one index per scene' if args.selection == 'scene' else 'joint'}, one open-loop plan per scene scored over 5 s. "
             f"Weights: `{args.weights or 'assets/trace/trace.pt'}`. ORCA scenes skipped (invalid start): {skipped}."
             + f" Guidance weights: waypoint {weights['waypoint']:g}, agent {weights['agent_avoidance']:g}, "
             f"obstacle {weights['obstacle_avoidance']:g}"
             + (f" (changed: {args.guidance_weights})." if args.guidance_weights else "."),
             f"Mean wall time per row: {np.mean(timings):.1f} s ({np.mean(timings) / len(scenes):.2f} s per scene).", "",
             "| method | guidance | guide err (m) | obstacle coll | agent coll | EMD speed | EMD lon acc | EMD lat acc |",
             "|---|---|---|---|---|---|---|---|"]
    for method, gname, m in rows:
        lines.append(f"| {method} | {gname} | {fmt(m['guide_err'])} | {fmt(m['obstacle'])} | {fmt(m['agent'])} | "
                     f"{fmt(m['emd_speed'])} | {fmt(m['emd_lon'])} | {fmt(m['emd_lat'])} |")
    return "\n".join(lines)


STANDARD_STEPS = np.arange(4, 49, 4)  # the literature's protocol: 12 future points at 2.5 Hz (4.8 s); gt[:, 0] = now
FULL_STEPS = np.arange(1, 53)  # TRACE's whole 5.2 s plan at 10 Hz


def min_ade_fde(samples: list, scenes: list[EvalScene], steps: np.ndarray = FULL_STEPS) -> tuple[float, float]:
    """Best-of-samples ADE / FDE over the gt indices `steps`; samples per scene (N, S, 53, 2) incl. now."""
    ade, fde = [], []
    for s, sc in zip(samples, scenes):
        err = np.linalg.norm(s[:, :, steps] - sc.gt[:, None, steps], axis=-1)  # (N, S, len(steps))
        ade.append(err.mean(-1).min(-1))
        fde.append(err[..., -1].min(-1))
    return float(np.mean(np.concatenate(ade))), float(np.mean(np.concatenate(fde)))


CV_ANGLE_STD = np.deg2rad(25.0)  # noisy constant velocity (CVM-S style): heading and speed perturbed
CV_SPEED_STD = 0.1


def constant_velocity(scenes: list[EvalScene], samples: int = 1, seed: int = 0) -> list[np.ndarray]:
    """Constant-velocity predictions from the last history step, per scene (N, samples, 53, 2) incl. now;
    with samples > 1 the heading (25 deg std) and speed (10 %) are perturbed, the first one unperturbed."""
    rng = np.random.default_rng(seed)
    out = []
    for sc in scenes:
        ego = sc.ctx.ego_past.numpy().astype(np.float64)
        v = (ego[:, -1, :2] - ego[:, -2, :2]) / 0.1  # ego frame; the current frame is the origin
        n = len(v)
        ang = rng.normal(0, CV_ANGLE_STD, (n, samples))
        scale = 1 + rng.normal(0, CV_SPEED_STD, (n, samples))
        ang[:, 0], scale[:, 0] = 0, 1
        c, s = np.cos(ang), np.sin(ang)
        vs = np.stack([c * v[:, :1] - s * v[:, 1:], s * v[:, :1] + c * v[:, 1:]], -1) * scale[..., None]  # (N, K, 2)
        steps = np.arange(sc.gt.shape[1])[None, None, :, None] * 0.1
        local = vs[:, :, None] * steps  # (N, K, T, 2)
        w = sc.ctx.world_from_agent.numpy().astype(np.float64)
        cw, sw = np.cos(w[:, 2])[:, None, None], np.sin(w[:, 2])[:, None, None]
        out.append(np.stack([w[:, 0, None, None] + cw * local[..., 0] - sw * local[..., 1],
                             w[:, 1, None, None] + sw * local[..., 0] + cw * local[..., 1]], -1))
    return out


def eth_ucy_training_splits(weights: Optional[str]) -> set[str]:
    """The leave-one-out splits whose ETH/UCY training caches trained these weights (from config.json)."""
    path = Path(weights or DEFAULT_WEIGHTS_FILE)
    if not path.with_name("config.json").is_file():
        raise FileNotFoundError(f"TRACE weights {path}: no config.json beside them (wrong --weights, "
                                "--mixed-weights or --split-weights path, or the model is not trained yet)")
    cfg = TraceConfig.from_json(path.with_name("config.json"))
    return {sp for sp in ETH_UCY for c in cfg.train.caches if Path(c).name == f"samples_eth_ucy_{sp}_train.npz"}


def held_out(weights: Optional[str], split: str) -> bool:
    """A model may be tested on a split only if no other split's training data (which holds this split's
    test scene) trained it."""
    return eth_ucy_training_splits(weights) <= {split}


def real_models(args, split: str) -> list[tuple[str, str]]:
    models = [("ORCA-only", args.weights), ("mixed", args.mixed_weights)]
    per_split = args.split_weights.replace("{split}", split) if args.split_weights else None
    if per_split:
        models.append(("ETH/UCY", per_split))
    wanted = [m.strip() for m in args.models.split(",")] if getattr(args, "models", None) else None
    return [(name, w) for name, w in models
            if (w or name == "ORCA-only") and held_out(w, split) and (wanted is None or name in wanted)]


def _free_samples(model, schedule, scenes, args, w: float, seed: int, progress: Progress) -> list[np.ndarray]:
    opts = SamplerOptions(samples=args.samples, steps=args.steps, w=w, mode="none")
    return run_row(model, schedule, scenes, set(), "none", opts, {}, seed, progress).samples


def table_forecast(args, splits: list[str], progress: Progress) -> tuple[list[str], list[tuple]]:
    """Best-of-K minADE / minFDE of unguided TRACE and of the constant-velocity baselines, every split."""
    lines = ["| model | split | w | agents | minADE 4.8 s | minFDE 4.8 s | minADE 5.2 s | minFDE 5.2 s |",
             "|---|---|---|---|---|---|---|---|"]
    results = []  # (model, split, w, agents, ade48, fde48, ade52, fde52)

    def add(name, split, w, n, samples, scenes):
        r = (name, split, w, n) + min_ade_fde(samples, scenes, STANDARD_STEPS) + min_ade_fde(samples, scenes, FULL_STEPS)
        results.append(r)
        lines.append(f"| {name} | {split} | {w} | {n} | " + " | ".join(fmt(v) for v in r[4:]) + " |")
        print(lines[-1], flush=True)

    jobs = [(split, name, wpath, w) for split in splits for name, wpath in real_models(args, split) for w in args.cfg_weights]
    done = 0
    for split in splits:
        scenes = load_forecast_batches(REPO / "cache" / f"samples_eth_ucy_{split}_test.npz", args.forecast_agents)
        n = sum(len(sc.gt) for sc in scenes)
        add("CV", split, "-", n, constant_velocity(scenes), scenes)
        add(f"CV-{args.samples}", split, "-", n, constant_velocity(scenes, args.samples, args.seed), scenes)
        for _, name, wpath, w in [j for j in jobs if j[0] == split]:
            model, cfg = load_model(wpath)
            schedule = Schedule.from_config(cfg.diffusion, args.steps)
            samples = _free_samples(model, schedule, scenes, args, w, args.seed, progress.sub(done / len(jobs), (done + 1) / len(jobs)))
            add(name, split, w, n, samples, scenes)
            done += 1
    return lines, results


def forecast_average(results: list[tuple], splits: list[str]) -> list[str]:
    """Mean over the splits of each (model, w) evaluated on all of them (the literature's 'AVG' column)."""
    lines = [f"| model | w | minADE 4.8 s | minFDE 4.8 s | minADE 5.2 s | minFDE 5.2 s |", "|---|---|---|---|---|---|"]
    keys = list(dict.fromkeys((r[0], r[2]) for r in results))
    for name, w in keys:
        rows = [r for r in results if (r[0], r[2]) == (name, w)]
        if {r[1] for r in rows} == set(splits):
            lines.append(f"| {name} | {w} | " + " | ".join(fmt(float(np.mean([r[i] for r in rows]))) for i in range(4, 8)) + " |")
    return lines


def table_guidance(args, splits: list[str], progress: Progress) -> list[str]:
    """Waypoint, perturbed-waypoint and social-group guidance on joint planning problems."""
    lines = ["| model | split | w | problems | waypoint err | perturbed err | group dist err |", "|---|---|---|---|---|---|---|"]
    weights = guidance_weights(args.guidance_weights, args.steps)
    jobs = [(split, name, wpath, w) for split in splits for name, wpath in real_models(args, split) for w in args.cfg_weights]
    for j, (split, name, wpath, w) in enumerate(jobs):
        model, cfg = load_model(wpath)
        schedule = Schedule.from_config(cfg.diffusion, args.steps)
        scenes = load_eval_scenes(REPO / "cache" / f"samples_eth_ucy_{split}_test.npz", args.scenes, args.max_agents,
                                  frame_stride=REAL_FRAME_STRIDE)
        sub = progress.sub(j / len(jobs), (j + 1) / len(jobs))
        opts = guided_options(args, w)
        wp = run_row(model, schedule, scenes, {"waypoint"}, "clean", opts, weights, args.seed, sub.sub(0, 1 / 3))
        wp_err = score(scenes, wp.positions, wp.headings, {"waypoint"})["guide_err"]
        rng = np.random.default_rng(args.seed)
        noisy_targets = [sc.gt[:, WAYPOINT_STEP + 1] + rng.normal(0, 2.0, (len(sc.gt), 2)) for sc in scenes]
        pw = run_row(model, schedule, scenes, {"waypoint"}, "clean", opts, weights, args.seed, sub.sub(1 / 3, 2 / 3),
                     targets_fn=lambda sc, k: noisy_targets[k])
        pw_err = score(scenes, pw.positions, pw.headings, {"waypoint"}, noisy_targets)["guide_err"]
        gr = run_row(model, schedule, scenes, {"groups"}, "clean", opts, weights, args.seed, sub.sub(2 / 3, 1.0))
        lines.append(f"| {name} | {split} | {w} | {len(scenes)} | {fmt(wp_err)} | {fmt(pw_err)} | {fmt(_group_loss(scenes, gr.positions))} |")
        print(lines[-1], flush=True)
    return lines


def table_real(args, progress: Progress) -> str:
    splits = args.splits.split(",")
    guide_splits = [sp for sp in args.guidance_splits.split(",") if sp]
    fc_lines, results = table_forecast(args, splits, progress.sub(0, 0.5))
    lines = ["# TRACE on ETH/UCY (Table 2 analog)", "",
             "Models: ORCA-only = trained on ORCA-Maps + ORCA-Interact; mixed = ORCA data + the ETH/UCY training set "
             "of one leave-one-out split; ETH/UCY = trained on one split's ETH/UCY training set only. A model is tested "
             "only on splits whose test scene none of its training data contains.", "",
             f"## Forecasting: best of {args.samples} samples, no guidance", "",
             f"Every test sample of each split (at most {args.forecast_agents}, spread evenly): an agent with a full 3 s "
             f"history and 5.2 s future at 10 Hz, {args.steps} denoising steps. 4.8 s = the literature's 12 points at "
             "2.5 Hz; 5.2 s = all 52 points of the plan. CV = constant velocity; "
             f"CV-{args.samples} = best of {args.samples} noisy constant-velocity predictions (heading 25 deg, speed 10 % std).", ""]
    lines += fc_lines + ["", "Mean over the splits:", ""] + forecast_average(results, splits)
    if guide_splits:
        lines += ["", "## Guidance", "",
                  f"Splits {', '.join(guide_splits)}: a planning problem = the agents (at most {args.max_agents}) of one "
                  f"recording at one frame, every 2 s, at most {args.scenes} problems; {args.samples} samples, clean guidance "
                  "with filtering. Errors (m): waypoint = min distance to the ground-truth position at 4 s; perturbed = to "
                  "that plus 2 m Gaussian noise; group dist err = mean |d - 1.5 m| of default-group members to their "
                  "nearest fellow member under social-group guidance.", ""]
        lines += table_guidance(args, guide_splits, progress.sub(0.5, 1.0))
    return "\n".join(lines)


def _group_loss(scenes: list[EvalScene], positions: list) -> float:
    """Mean |d - 1.5 m| of group members to their nearest fellow member (default groups), over 5 s."""
    errs = []
    for sc, p in zip(scenes, positions):
        for members in G.default_groups(sc.gt[:, 0], sc.gt_headings[:, 0]):
            q = p[members]
            d = np.linalg.norm(q[:, None] - q[None], axis=-1)
            d[np.arange(len(q)), np.arange(len(q))] = np.inf
            errs.append(np.abs(d.min(1) - G.GROUP_DISTANCE).mean())
    return float(np.mean(errs)) if errs else float("nan")


def main(argv: Optional[list[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m trace_pace_addon eval trace",
                                description="Reproduce TRACE's Table 1 (ORCA-Maps) or a Table 2 analog (ETH/UCY).")
    p.add_argument("--table", choices=("orca", "real"), required=True)
    p.add_argument("--weights", help="TRACE weights (default: assets/trace/trace.pt)")
    p.add_argument("--mixed-weights", help="real: weights of a model trained on ORCA data and one split's ETH/UCY data")
    p.add_argument("--split-weights", default="assets/trace/eth_ucy/{split}/trace.pt",
                   help="real: per-split ETH/UCY weights, '{split}' replaced by the split name ('' for none)")
    p.add_argument("--cache", default=str(REPO / "cache" / "samples_orca_maps_test.npz"))
    p.add_argument("--orca-scenes", default=str(REPO / "cache" / "orca_maps" / "scenes_test.npz"))
    p.add_argument("--splits", default=",".join(ETH_UCY), help="real: comma-separated leave-one-out splits")
    p.add_argument("--models", help="real: only these models (comma-separated: ORCA-only,mixed,ETH/UCY)")
    p.add_argument("--cfg-weights", default="0,-0.5", help="real: classifier-free weights w to test (comma-separated)")
    p.add_argument("--guidance-splits", default="eth", help="real: splits of the guidance table ('' for none)")
    p.add_argument("--forecast-agents", type=int, default=1000, help="real: at most this many test samples per split")
    p.add_argument("--scenes", type=int, default=100, help="at most this many test scenes (per split)")
    p.add_argument("--max-agents", type=int, default=20, help="real: agents planned per scene")
    p.add_argument("--samples", type=int, default=20)
    p.add_argument("--steps", type=int, default=10, help="denoising steps (100 = faithful)")
    p.add_argument("--w", type=float, default=0.0, help="orca: classifier-free weight")
    p.add_argument("--guidance-grad", choices=("denoiser", "x0"), default="denoiser",
                   help="clean guidance gradient through the denoiser (reference) or on x0 only (fast)")
    p.add_argument("--guidance-weights", help="override guidance weights, 'name=value,...' (default: the released ones)")
    p.add_argument("--selection", choices=("scene", "joint"), default="scene",
                   help="with agent avoidance or groups: one sample index per scene (the reference) or a joint choice")
    p.add_argument("--rows", help="orca: only these guidance rows (comma-separated: none,obstacle,agent,waypoint,all)")
    p.add_argument("--no-orca", action="store_true", help="orca: skip the ORCA baseline row")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", help="markdown file (default docs/results/trace_<table>.md)")
    args = p.parse_args(argv)
    args.cfg_weights = [float(w) for w in args.cfg_weights.split(",")]
    torch.set_num_threads(args.threads)
    progress = terminal_progress()
    text = (table_orca if args.table == "orca" else table_real)(args, progress)
    command = "python -m trace_pace_addon eval trace " + " ".join(argv if argv is not None else sys.argv[1:])
    out = Path(args.out or REPO / "docs" / "results" / f"trace_{args.table}.md")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text + f"\n\nCommand: `{command}`\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
