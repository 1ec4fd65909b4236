"""TRACE on real pedestrians, a Table 2 analog (`python -m trace_pace_addon eval trace --table real`).

ETH/UCY leave-one-out test splits: best-of-20 minADE / minFDE over 5.2 s against constant velocity, for
w = 0 and w = -0.5, plus waypoint / perturbed-waypoint / social-group guidance errors, with the paper's
Table 2 guidance errors (nuScenes, closed loop: a different dataset and protocol) beside ours.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from ..progress import Progress
from ..trace import guidance as G
from ..trace.config import TraceConfig
from ..trace.diffusion import Schedule
from ..trace.planner import DEFAULT_WEIGHTS_FILE, load_model
from ..trace.sampler import SamplerOptions
from .report import PAPER_TABLE2, beside, fmt
from .trace_problems import (WAYPOINT_STEP, EvalScene, SamplingOptions, guidance_weights, load_eval_scenes,
                             load_forecast_batches, run_row, score)

ETH_UCY = ("eth", "hotel", "univ", "zara1", "zara2")
REAL_FRAME_STRIDE = 20  # ETH/UCY: a planning problem every 2 s of each recording
STANDARD_STEPS = np.arange(4, 49, 4)  # the literature's protocol: 12 future points at 2.5 Hz (4.8 s); gt[:, 0] = now
FULL_STEPS = np.arange(1, 53)  # TRACE's whole 5.2 s plan at 10 Hz
CV_ANGLE_STD = np.deg2rad(25.0)  # noisy constant velocity (CVM-S style): heading and speed perturbed
CV_SPEED_STD = 0.1


@dataclass(frozen=True, kw_only=True)
class Table2Options(SamplingOptions):
    cache_dir: Path  # the folder of samples_eth_ucy_<split>_test.npz
    mixed_weights: Optional[str] = None  # a model trained on ORCA data and one split's ETH/UCY data
    split_weights: Optional[str] = None  # per-split ETH/UCY weights, '{split}' replaced by the split name
    splits: tuple[str, ...] = ETH_UCY
    models: Optional[tuple[str, ...]] = None  # only these (ORCA-only, mixed, ETH/UCY)
    cfg_weights: tuple[float, ...] = (0.0, -0.5)
    guidance_splits: tuple[str, ...] = ("eth",)
    forecast_agents: int = 1000  # at most this many test samples per split
    max_agents: int = 20  # agents planned per guidance problem

    def test_cache(self, split: str) -> Path:
        return Path(self.cache_dir) / f"samples_eth_ucy_{split}_test.npz"


def min_ade_fde(samples: list, scenes: list[EvalScene], steps: np.ndarray = FULL_STEPS) -> tuple[float, float]:
    """Best-of-samples ADE / FDE over the gt indices `steps`; samples per scene (N, S, 53, 2) incl. now."""
    ade, fde = [], []
    for s, sc in zip(samples, scenes):
        err = np.linalg.norm(s[:, :, steps] - sc.gt[:, None, steps], axis=-1)  # (N, S, len(steps))
        ade.append(err.mean(-1).min(-1))
        fde.append(err[..., -1].min(-1))
    return float(np.mean(np.concatenate(ade))), float(np.mean(np.concatenate(fde)))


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


def real_models(options: Table2Options, split: str) -> list[tuple[str, Optional[str]]]:
    models = [("ORCA-only", options.weights), ("mixed", options.mixed_weights)]
    per_split = options.split_weights.replace("{split}", split) if options.split_weights else None
    if per_split:
        models.append(("ETH/UCY", per_split))
    return [(name, w) for name, w in models
            if (w or name == "ORCA-only") and held_out(w, split) and (options.models is None or name in options.models)]


def _free_samples(model, schedule, scenes, options: Table2Options, w: float, progress: Progress) -> list[np.ndarray]:
    opts = SamplerOptions(samples=options.samples, steps=options.steps, w=w, mode="none")
    return run_row(model, schedule, scenes, set(), "none", opts, {}, options.seed, progress).samples


def table_forecast(options: Table2Options, progress: Progress) -> tuple[list[str], list[tuple]]:
    """Best-of-K minADE / minFDE of unguided TRACE and of the constant-velocity baselines, every split."""
    lines = ["| model | split | w | agents | minADE 4.8 s | minFDE 4.8 s | minADE 5.2 s | minFDE 5.2 s |",
             "|---|---|---|---|---|---|---|---|"]
    results = []  # (model, split, w, agents, ade48, fde48, ade52, fde52)

    def add(name, split, w, n, samples, scenes):
        r = (name, split, w, n) + min_ade_fde(samples, scenes, STANDARD_STEPS) + min_ade_fde(samples, scenes, FULL_STEPS)
        results.append(r)
        lines.append(f"| {name} | {split} | {w} | {n} | " + " | ".join(fmt(v) for v in r[4:]) + " |")
        print(lines[-1], flush=True)

    jobs = [(split, name, wpath, w) for split in options.splits for name, wpath in real_models(options, split)
            for w in options.cfg_weights]
    done = 0
    for split in options.splits:
        scenes = load_forecast_batches(options.test_cache(split), options.forecast_agents)
        n = sum(len(sc.gt) for sc in scenes)
        add("CV", split, "-", n, constant_velocity(scenes), scenes)
        add(f"CV-{options.samples}", split, "-", n, constant_velocity(scenes, options.samples, options.seed), scenes)
        for _, name, wpath, w in [j for j in jobs if j[0] == split]:
            model, cfg = load_model(wpath)
            schedule = Schedule.from_config(cfg.diffusion, options.steps)
            samples = _free_samples(model, schedule, scenes, options, w, progress.sub(done / len(jobs), (done + 1) / len(jobs)))
            add(name, split, w, n, samples, scenes)
            done += 1
    return lines, results


def forecast_average(results: list[tuple], splits) -> list[str]:
    """Mean over the splits of each (model, w) evaluated on all of them (the literature's 'AVG' column)."""
    lines = [f"| model | w | minADE 4.8 s | minFDE 4.8 s | minADE 5.2 s | minFDE 5.2 s |", "|---|---|---|---|---|---|"]
    keys = list(dict.fromkeys((r[0], r[2]) for r in results))
    for name, w in keys:
        rows = [r for r in results if (r[0], r[2]) == (name, w)]
        if {r[1] for r in rows} == set(splits):
            lines.append(f"| {name} | {w} | " + " | ".join(fmt(float(np.mean([r[i] for r in rows]))) for i in range(4, 8)) + " |")
    return lines


def table_guidance(options: Table2Options, progress: Progress) -> list[str]:
    """Waypoint, perturbed-waypoint and social-group guidance on joint planning problems."""
    lines = ["| model | split | w | problems | waypoint err (paper) | perturbed err (paper) | group dist err (paper) |",
             "|---|---|---|---|---|---|---|"]
    weights = guidance_weights(options.guidance_weights, options.steps)
    jobs = [(split, name, wpath, w) for split in options.guidance_splits for name, wpath in real_models(options, split)
            for w in options.cfg_weights]
    for j, (split, name, wpath, w) in enumerate(jobs):
        model, cfg = load_model(wpath)
        schedule = Schedule.from_config(cfg.diffusion, options.steps)
        scenes = load_eval_scenes(options.test_cache(split), options.scenes, options.max_agents,
                                  frame_stride=REAL_FRAME_STRIDE)
        sub = progress.sub(j / len(jobs), (j + 1) / len(jobs))
        opts = options.sampler(w)
        wp = run_row(model, schedule, scenes, {"waypoint"}, "clean", opts, weights, options.seed, sub.sub(0, 1 / 3))
        wp_err = score(scenes, wp.positions, wp.headings, {"waypoint"})["guide_err"]
        rng = np.random.default_rng(options.seed)
        noisy_targets = [sc.gt[:, WAYPOINT_STEP + 1] + rng.normal(0, 2.0, (len(sc.gt), 2)) for sc in scenes]
        pw = run_row(model, schedule, scenes, {"waypoint"}, "clean", opts, weights, options.seed, sub.sub(1 / 3, 2 / 3),
                     targets_fn=lambda sc, k: noisy_targets[k])
        pw_err = score(scenes, pw.positions, pw.headings, {"waypoint"}, noisy_targets)["guide_err"]
        gr = run_row(model, schedule, scenes, {"groups"}, "clean", opts, weights, options.seed, sub.sub(2 / 3, 1.0))
        paper = PAPER_TABLE2.get((name, w), (None, None, None))
        lines.append(f"| {name} | {split} | {w} | {len(scenes)} | {beside(wp_err, paper[0])} | "
                     f"{beside(pw_err, paper[1])} | {beside(_group_loss(scenes, gr.positions), paper[2])} |")
        print(lines[-1], flush=True)
    return lines


def table_real(options: Table2Options, progress: Progress) -> str:
    fc_lines, results = table_forecast(options, progress.sub(0, 0.5))
    lines = ["# TRACE on ETH/UCY (Table 2 analog)", "",
             "Models: ORCA-only = trained on ORCA-Maps + ORCA-Interact; mixed = ORCA data + the ETH/UCY training set "
             "of one leave-one-out split; ETH/UCY = trained on one split's ETH/UCY training set only. A model is tested "
             "only on splits whose test scene none of its training data contains.", "",
             f"## Forecasting: best of {options.samples} samples, no guidance", "",
             f"Every test sample of each split (at most {options.forecast_agents}, spread evenly): an agent with a full 3 s "
             f"history and 5.2 s future at 10 Hz, {options.steps} denoising steps. 4.8 s = the literature's 12 points at "
             "2.5 Hz; 5.2 s = all 52 points of the plan. CV = constant velocity; "
             f"CV-{options.samples} = best of {options.samples} noisy constant-velocity predictions (heading 25 deg, "
             "speed 10 % std). The paper reports no forecasting errors: nothing to put beside these.", ""]
    lines += fc_lines + ["", "Mean over the splits:", ""] + forecast_average(results, options.splits)
    if options.guidance_splits:
        lines += ["", "## Guidance", "",
                  f"Splits {', '.join(options.guidance_splits)}: a planning problem = the agents (at most "
                  f"{options.max_agents}) of one recording at one frame, every 2 s, at most {options.scenes} problems; "
                  f"{options.samples} samples, clean guidance with filtering. Errors (m): waypoint = min distance to the "
                  "ground-truth position at 4 s; perturbed = to that plus 2 m Gaussian noise; group dist err = mean "
                  "|d - 1.5 m| of default-group members to their nearest fellow member under social-group guidance. "
                  "In brackets: the paper's Table 2 guidance error of TRACE trained on mixed data (beside our mixed "
                  "model, same w) and on real data only (beside our ETH/UCY model, w = -0.5); nuScenes, closed loop, "
                  "waypoint 9 s ahead, so not the same protocol.", ""]
        lines += table_guidance(options, progress.sub(0.5, 1.0))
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
