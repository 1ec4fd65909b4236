"""The first results table: the ORCA baseline against ETH/UCY ground truth and on ORCA-Maps test scenes
(`python -m trace_pace_addon eval orca`; `evaluate` then `render`).

1. ETH/UCY (the five leave-one-out test scenes): every WINDOW_STEP s, the pedestrians present for the
   whole next HORIZON s become CrowdScene agents at their ground-truth start (position, heading, mean
   speed), with one timed waypoint: their ground-truth position HORIZON s later. ORCA plans them all
   together; realism EMD (metrics.realism_emd) compares ORCA's trajectories with the ground truth of
   the same windows. A reference row compares the ground truth of the split's training scenes with the
   test scene (how far apart two real datasets are).
2. ORCA-Maps test split: each scene replanned by the baseline from its initial state, with the
   generator's goals as waypoints (goal k timed at the moment goal k+1 was drawn, goals inside obstacles
   dropped); agent / obstacle collision rates and realism EMD against the test split's ground truth.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from ..metrics import TOUCH_TOLERANCE
from ..progress import Progress

HORIZON = 8.0  # seconds between an ETH/UCY agent's start and its goal
WINDOW_STEP = 10.0  # seconds between two ETH/UCY start times
DT = 0.1
ETH_RADIUS = 0.25  # extent 0.5 m
MIN_GAP = 0.12  # of two ETH/UCY pedestrians closer than this at the start, only the first is planned
ORCA_EXTENT = 0.8
EMD_KEYS = ("speed", "lon_acc", "lat_acc", "jerk")
TEST_SCENES = {"eth": "biwi_eth", "hotel": "biwi_hotel", "univ": "students001+003", "zara1": "crowds_zara01",
               "zara2": "crowds_zara02"}


@dataclass(frozen=True, kw_only=True)
class OrcaBaselineOptions:
    orca_maps: Path  # the ORCA-Maps folder with scenes_test.npz
    eth_ucy_root: Optional[Path] = None  # ETH/UCY data folder (None: data.eth_ucy's default)


def _windows(timeline: dict, frames: int, step: int):
    """(start frame, agent indices) for every window of `frames` frames where some agents exist throughout."""
    avail = timeline["available"]
    csum = np.concatenate([np.zeros((avail.shape[0], 1), dtype=np.int64), np.cumsum(avail, axis=1)], axis=1)
    for s in range(0, avail.shape[1] - frames + 1, step):
        agents = np.flatnonzero(csum[:, s + frames] - csum[:, s] == frames)
        if len(agents):
            yield s, agents


def _eth_window_scene(timeline: dict, start: int, agents: np.ndarray, frames: int):
    """A CrowdScene for one ETH/UCY window, and the indices (into `agents`) that were planned."""
    from ..scene import CrowdScene

    pos = timeline["positions"][agents, start:start + frames]
    keep: list[int] = []
    for i in range(len(agents)):
        if all(np.linalg.norm(pos[i, 0] - pos[j, 0]) >= MIN_GAP for j in keep):
            keep.append(i)
    p0 = pos[keep, 0]
    d = np.linalg.norm(p0[:, None] - p0[None], axis=-1) + np.eye(len(keep)) * 1e9
    radii = np.clip(0.5 * d.min(axis=1) - 0.005, 0.05, ETH_RADIUS)
    out = []
    for k, i in enumerate(keep):
        path = float(np.linalg.norm(np.diff(pos[i], axis=0), axis=1).sum())
        out.append({"id": f"p{agents[i]}", "position": pos[i, 0].tolist(),
                    "heading": float(timeline["headings"][agents[i], start]),
                    "speed": float(min(path / HORIZON, 5.0)), "body": {"radius": float(radii[k])},
                    "waypoints": [{"position": pos[i, -1].tolist(), "time": HORIZON}]})
    scene = CrowdScene.from_dict({"version": 1, "duration": HORIZON, "agents": out})
    return scene, np.array(keep)


def _emd_row(pred: list[np.ndarray], gt: list[np.ndarray]) -> dict:
    from ..metrics import realism_emd
    return realism_emd(np.concatenate(pred), np.concatenate(gt), DT)


def eval_eth_ucy(root: Optional[str | Path], progress: Progress) -> list[dict]:
    from ..data.eth_ucy import HELD_OUT, leave_one_out_split
    from ..data.samples import eth_ucy_timelines
    from ..metrics import agent_collision_rate
    from ..orca import plan_orca

    frames = int(round(HORIZON / DT)) + 1
    step = int(round(WINDOW_STEP / DT))
    rows = []
    for h, held_out in enumerate(HELD_OUT):
        train, _, test = leave_one_out_split(root, held_out)
        pred, gt, counts = [], [], []
        coll = {k: [] for k in ("orca", "gt", "orca_disk", "gt_disk")}
        windows = [(t, s, a) for t in eth_ucy_timelines(test) for s, a in _windows(t, frames, step)]
        for w, (timeline, start, agents) in enumerate(windows):
            scene, keep = _eth_window_scene(timeline, start, agents, frames)
            positions, _ = plan_orca(scene)
            truth = timeline["positions"][agents[keep], start:start + frames]
            pred.append(positions)
            gt.append(truth)
            radii = scene.radii()
            for key, p in (("orca", positions), ("gt", truth)):
                coll[key].append(agent_collision_rate(p, radii) * len(keep))
                coll[f"{key}_disk"].append(agent_collision_rate(p, radii, tolerance=TOUCH_TOLERANCE) * len(keep))
            counts.append(len(keep))
            progress.report((h + (w + 1) / len(windows)) / len(HELD_OUT), f"ETH/UCY {held_out} window {w + 1}")
        train_gt = [t["positions"][a, s:s + frames] for t in eth_ucy_timelines(train)
                    for s, a in _windows(t, frames, frames - 1)]
        rows.append({"scene": held_out, "windows": len(windows), "agents": int(sum(counts)),
                     "orca": _emd_row(pred, gt), "train_gt": _emd_row(train_gt, gt),
                     **{f"coll_{k}": sum(v) / sum(counts) for k, v in coll.items()}})
    return rows


def _maps_scene(s: dict):
    """A CrowdScene replanning one ORCA-Maps scene from its initial state with the generator's goals."""
    from shapely.geometry import Point, Polygon
    from shapely.ops import unary_union

    from ..scene import CrowdScene

    duration = (s["positions"].shape[1] - 1) * DT
    blocked = unary_union([Polygon(o) for o in s["obstacles"]]) if s["obstacles"] else None
    agents = []
    for i in range(len(s["radii"])):
        goals, times = s["goals"][i], s["goal_times"][i]
        n = int(np.isfinite(times).sum())
        wps = []
        for k in range(n):
            if blocked is not None and blocked.distance(Point(goals[k])) < 0.05:
                continue
            t = float(times[k + 1]) if k + 1 < n else None
            wps.append({"position": goals[k].astype(float).tolist(),
                        **({"time": t} if t is not None and 0 < t <= duration else {})})
        agents.append({"id": f"a{i}", "position": s["positions"][i, 0].astype(float).tolist(),
                       "heading": float(s["headings"][i, 0]), "speed": float(s["pref_speeds"][i]),
                       "body": {"radius": float(s["radii"][i])}, "waypoints": wps})
    return CrowdScene.from_dict({"version": 1, "duration": duration, "agents": agents,
                                 "obstacles": [{"polygon": o.astype(float).tolist()} for o in s["obstacles"]]})


def eval_orca_maps(orca_maps: Path, progress: Progress) -> dict:
    from ..data.orca_gen import load_scenes
    from ..maps import WorldRaster
    from ..metrics import agent_collision_rate, obstacle_collision_rate, obstacle_disk_collision_rate
    from ..orca import plan_orca

    path = Path(orca_maps) / "scenes_test.npz"
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: run `python -m trace_pace_addon data orca-maps "
                                f"--scenes 1000 --seed 0 --out {orca_maps}` first")
    scenes = load_scenes(path)
    sums = {f"{k}_{who}": 0.0 for k in ("agent", "agent_disk", "obst", "obst_disk") for who in ("orca", "gt")}
    agents = frames = 0
    pred, gt = [], []
    for g, s in enumerate(scenes):
        scene = _maps_scene(s)
        positions, headings = plan_orca(scene)
        raster = WorldRaster.from_polygons(s["obstacles"], [], s["bounds"])
        n, t = positions.shape[:2]
        for who, p, h in (("orca", positions, headings), ("gt", s["positions"], s["headings"])):
            sums[f"agent_{who}"] += agent_collision_rate(p, s["radii"]) * n
            sums[f"agent_disk_{who}"] += agent_collision_rate(p, s["radii"], tolerance=TOUCH_TOLERANCE) * n
            sums[f"obst_{who}"] += obstacle_collision_rate(p, h, raster, ORCA_EXTENT, ORCA_EXTENT) * n * t
            sums[f"obst_disk_{who}"] += obstacle_disk_collision_rate(p, s["radii"], s["obstacles"]) * n * t
        agents += n
        frames += n * t
        pred.append(positions)
        gt.append(s["positions"])
        progress.report((g + 1) / len(scenes), f"ORCA-Maps test scene {g + 1}/{len(scenes)}")
    return {"scenes": len(scenes), "agents": agents, "emd": _emd_row(pred, gt),
            **{k: v / (agents if k.startswith("agent") else frames) for k, v in sums.items()}}


def evaluate(options: OrcaBaselineOptions, progress: Progress) -> tuple[list[dict], dict]:
    """Both parts: the ETH/UCY rows and the ORCA-Maps scores."""
    eth_rows = eval_eth_ucy(options.eth_ucy_root, progress.sub(0.0, 0.6))
    return eth_rows, eval_orca_maps(Path(options.orca_maps), progress.sub(0.6, 1.0))


def _fmt(emd: dict) -> str:
    return " | ".join(f"{emd[k]:.4f}" for k in EMD_KEYS) + f" | {np.mean([emd[k] for k in EMD_KEYS]):.4f}"


def render(eth_rows: list[dict], maps: dict, command: str, seconds: float) -> str:
    lines = [
        "# ORCA baseline",
        "",
        "The rule-based baseline (`trace_pace_addon/orca.py`: RVO2 at 60 Hz, waypoints in order, a visibility",
        "roadmap around obstacles) against ground truth. Realism EMD as in reference/TRACE.md (0.5 s, 40 bins,",
        "speed [0, 2] m/s, lon/lat acceleration and jerk [-1, 1]); lower is closer to the ground truth.",
        "",
        f"Command: `{command}` ({seconds:.0f} s on this machine's CPU).",
        "",
        "## 1. ETH/UCY test scenes: ORCA vs ground truth",
        "",
        f"Every {WINDOW_STEP:g} s of each held-out scene, the pedestrians present for the next {HORIZON:g} s start at",
        f"their ground-truth state with one waypoint, their ground-truth position {HORIZON:g} s later, timed at",
        f"{HORIZON:g} s (radius <= {ETH_RADIUS} m). Realism EMD of the planned {HORIZON:g} s trajectories against the",
        "ground truth of the same windows. `train GT` compares the split's training scenes' ground truth",
        "(8 s windows) with the test scene: the gap between two real datasets, for scale. Agent collision",
        "rate: fraction of planned pedestrians whose disks ever overlap, for ORCA and for the ground truth;",
        f"disk = the paper's scoring, with a {TOUCH_TOLERANCE * 100:g} cm tolerance for touching; old = no tolerance.",
        "",
        "| test scene | windows | agents | trajectories | speed | lon acc | lat acc | jerk | mean | "
        "agent coll. disk (ORCA / GT) | agent coll. old (ORCA / GT) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in eth_rows:
        name = f"{r['scene']} ({TEST_SCENES[r['scene']]})"
        lines.append(f"| {name} | {r['windows']} | {r['agents']} | ORCA | {_fmt(r['orca'])} "
                     f"| {r['coll_orca_disk']:.3f} / {r['coll_gt_disk']:.3f} | {r['coll_orca']:.3f} / {r['coll_gt']:.3f} |")
        lines.append(f"| | | | train GT | {_fmt(r['train_gt'])} | | |")
    mean_orca = {k: np.mean([r["orca"][k] for r in eth_rows]) for k in EMD_KEYS}
    mean_train = {k: np.mean([r["train_gt"][k] for r in eth_rows]) for k in EMD_KEYS}
    lines += [f"| **mean of 5** | | | ORCA | {_fmt(mean_orca)} | | |",
              f"| | | | train GT | {_fmt(mean_train)} | | |", ""]
    lines += [
        "## 2. ORCA-Maps test split: replanned by the baseline",
        "",
        f"{maps['scenes']} test scenes ({maps['agents']} agents), each replanned from its initial state with the",
        "generator's goals as waypoints (goal k timed when goal k+1 was drawn). Collision rates as the paper",
        "scores them (metrics.py, disk): agent = fraction of agents whose disks ever overlap; obstacle = fraction of",
        "(agent, frame) pairs whose disk overlaps an obstacle polygon; both with a "
        f"{TOUCH_TOLERANCE * 100:g} cm tolerance for touching.",
        "Kept for one release (old): agent without the tolerance; obstacle = any of the 10 x 10 footprint points",
        f"({ORCA_EXTENT} m square) off the walkable raster, which the collision-free ground truth fails by its corners.",
        "",
        "| trajectories | agent coll. (disk) | agent coll. (old) | obstacle coll. (disk) | obstacle coll. (box, old) "
        "| speed | lon acc | lat acc | jerk | mean EMD |",
        "|---|---|---|---|---|---|---|---|---|---|",
        *(f"| {name} | {maps[f'agent_disk_{who}']:.4f} | {maps[f'agent_{who}']:.4f} | {maps[f'obst_disk_{who}']:.4f} "
          f"| {maps[f'obst_{who}']:.4f} | {emd} |"
          for name, who, emd in (("ORCA baseline (replanned)", "orca", _fmt(maps["emd"])),
                                 ("ground truth (generator)", "gt", "0 | 0 | 0 | 0 | 0"))),
        "",
    ]
    return "\n".join(lines)
