"""TRACE against the paper's Table 1 (`python -m trace_pace_addon eval trace --table orca`).

Held-out ORCA-Maps test scenes, every agent of a scene planned jointly from its first frame with a full
history (t0 = 3 s), 20 samples, one open-loop plan scored over its first 5 s. Rows: no guidance / obstacle /
agent / waypoint (the ground-truth position at 4 s, any-time loss) / all three, for TRACE (clean guidance +
filtering), TRACE-Filter (filtering only) and TRACE-Noisy, plus ORCA (RVO2 given the same waypoint as its
goal) and the ground truth. Realism: EMD of speed and longitudinal / lateral acceleration histograms against
the ground-truth test futures. The paper's numbers are printed beside ours, row by row.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from ..progress import Progress
from ..trace.diffusion import Schedule
from ..trace.planner import load_model
from .report import PAPER_TABLE1, beside, fmt
from .trace_problems import (EVAL_STEPS, WAYPOINT_STEP, EvalScene, SamplingOptions, guidance_weights,
                             load_eval_scenes, run_row, score, with_obstacles)

GUIDANCE_ROWS = (("none", set()), ("obstacle", {"obstacle"}), ("agent", {"agent"}), ("waypoint", {"waypoint"}),
                 ("all three", {"obstacle", "agent", "waypoint"}))
METHODS = (("TRACE", "clean"), ("TRACE-Filter", "filter"), ("TRACE-Noisy", "noisy"))


@dataclass(frozen=True, kw_only=True)
class Table1Options(SamplingOptions):
    cache: Path  # the ORCA-Maps test sample cache (samples_orca_maps_test.npz)
    orca_scenes: Path  # its scenes (scenes_test.npz): obstacle polygons and the ORCA baseline's start
    w: float = 0.0  # classifier-free weight
    rows: Optional[tuple[str, ...]] = None  # only these guidance rows (none, obstacle, agent, waypoint, all)
    methods: Optional[tuple[str, ...]] = None  # only these of METHODS' names (TRACE, TRACE-Filter, TRACE-Noisy)
    orca: bool = True  # the ORCA baseline row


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


def _jobs(rows: Optional[tuple[str, ...]], methods: Optional[tuple[str, ...]] = None) -> list[tuple]:
    unknown = set(methods or ()) - {m for m, _ in METHODS}
    if unknown:
        raise ValueError(f"eval trace --methods: unknown {', '.join(sorted(unknown))} "
                         f"(expected some of {', '.join(m for m, _ in METHODS)})")
    jobs = [("TRACE", "none", "none", set())] + [(m, mode, g, kinds) for g, kinds in GUIDANCE_ROWS[1:]
                                                 for m, mode in METHODS]
    if rows:
        jobs = [j for j in jobs if j[2].split()[0] in set(rows)]
    if methods:
        jobs = [j for j in jobs if j[0] in set(methods)]
    return jobs


def table_orca(options: Table1Options, progress: Progress) -> str:
    model, cfg = load_model(options.weights)
    schedule = Schedule.from_config(cfg.diffusion, options.steps)
    scenes = with_obstacles(load_eval_scenes(Path(options.cache), options.scenes), Path(options.orca_scenes))
    weights = guidance_weights(options.guidance_weights, options.steps)
    opts = options.sampler(options.w)
    jobs = _jobs(options.rows, options.methods)
    rows, timings = [], []
    for j, (method, mode, gname, kinds) in enumerate(jobs):
        t0 = time.perf_counter()
        r = run_row(model, schedule, scenes, kinds, mode, opts, weights, options.seed,
                    progress.sub(j / (len(jobs) + 1), (j + 1) / (len(jobs) + 1)))
        timings.append(time.perf_counter() - t0)
        rows.append((method, gname, score(scenes, r.positions, r.headings, kinds)))
        print(f"{method:13s} {gname:10s} " + " ".join(f"{k}={fmt(v)}" for k, v in rows[-1][2].items()), flush=True)
    skipped = 0
    if options.orca:
        p, h, skipped = orca_row(scenes, Path(options.orca_scenes), progress.sub(len(jobs) / (len(jobs) + 1), 1.0))
        rows.append(("ORCA", "waypoint (goal)", score(scenes, p, h, {"waypoint"})))
        print("ORCA          " + " ".join(f"{k}={fmt(v)}" for k, v in rows[-1][2].items()), flush=True)
    gt_pos = [s.gt[:, :EVAL_STEPS + 1] for s in scenes]
    rows.append(("ground truth", "-", score(scenes, gt_pos, [s.gt_headings[:, :EVAL_STEPS + 1] for s in scenes], {"waypoint"})))
    agents = sum(len(s.gt) for s in scenes)
    lines = [f"# TRACE on ORCA-Maps (Table 1 analog)", "",
             f"{len(scenes)} held-out ORCA-Maps scenes of `{Path(options.cache).name}` ({agents} agents), {options.samples} samples, "
             f"{options.steps} denoising steps, w = {options.w}, clean-guidance gradient through "
             f"{'the denoiser' if options.guidance_grad == 'denoiser' else 'x0 only'}, sample selection with coupled losses: "
             f"{'one index per scene' if options.selection == 'scene' else 'joint'}, one open-loop plan per scene scored over 5 s. "
             f"Weights: `{options.weights or 'assets/trace/trace.pt'}`. ORCA scenes skipped (invalid start): {skipped}."
             + f" Guidance weights: waypoint {weights['waypoint']:g}, agent {weights['agent_avoidance']:g}, "
             f"obstacle {weights['obstacle_avoidance']:g}"
             + (f" (changed: {options.guidance_weights})." if options.guidance_weights else "."),
             f"Mean wall time per row: {np.mean(timings):.1f} s ({np.mean(timings) / len(scenes):.2f} s per scene).", "",
             *COLUMNS_NOTE, "",
             "| method | guidance | guide err (m) | obstacle coll (disk) | obstacle coll (box, old) | agent coll (disk) | "
             "agent coll (old) | EMD speed | EMD lon acc | EMD lat acc |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for method, gname, m in rows:
        paper = PAPER_TABLE1.get((gname, method), (None,) * 6)
        lines.append(f"| {method} | {gname} | {beside(m['guide_err'], paper[0] if m['guide_err'] == m['guide_err'] else None)} | "
                     f"{beside(m['obstacle_disk'], paper[1])} | {fmt(m['obstacle'])} | {beside(m['agent_disk'], paper[2])} | "
                     f"{fmt(m['agent'])} | {beside(m['emd_speed'], paper[3])} | {beside(m['emd_lon'], paper[4])} | "
                     f"{beside(m['emd_lat'], paper[5])} |")
    return "\n".join(lines)


COLUMNS_NOTE = (
    "The paper's Table 1 number in brackets beside ours (its VAE rows and our ORCA row have no counterpart).",
    "Collisions as the paper scores them: obstacle (disk) = fraction of (agent, frame) pairs whose 0.4 m disk",
    "overlaps an obstacle polygon; agent (disk) = fraction of agents whose disks ever overlap; both with a",
    "1 cm tolerance for touching (metrics.TOUCH_TOLERANCE), so the collision-free ground truth scores 0.",
    "Kept for one release: obstacle (box, old) = any of the 10 x 10 points of the 0.8 m footprint box off the",
    "walkable raster (its corners reach 0.57 m: the ground truth scores ~0.1); agent (old) = disks, no tolerance.",
)
