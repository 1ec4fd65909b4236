"""TRACE planning quality on whole authored scenes (closed loop, replanning every 2 s), next to ORCA.

For the demo scene (`pipeline.default_scene`, 10 agents, 12 s) and a 20-agent two-way crossing (16 s),
over several seeds: how far each agent ends from its last waypoint (mean, max), the share of agents that
end within 0.5 m of it, the agent collision rate (disks overlap at some frame) and the share of frames
whose footprint touches an obstacle. Any TRACE planner option can be set, e.g. `--option selection=scene`.

    python bench/trace_scene_quality.py [--seeds 3] [--option name=value ...] [--threads 2]
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.bench_trace import bench_scene  # noqa: E402
from trace_pace_addon import maps, metrics  # noqa: E402
from trace_pace_addon.pipeline import default_scene, plan  # noqa: E402
from trace_pace_addon.scene import CrowdScene  # noqa: E402

REACHED = 0.5


def crossing_scene() -> CrowdScene:
    """The speed benchmark's 20-agent crossing, given time to arrive."""
    scene = bench_scene()
    return dataclasses.replace(scene, duration=16.0)


def scores(scene: CrowdScene, positions: np.ndarray, headings: np.ndarray) -> dict:
    goals = np.array([a.waypoints[-1].position for a in scene.agents])
    ends = np.linalg.norm(positions[:, -1] - goals, axis=-1)
    size = 2 * float(np.mean(scene.radii()))
    return {"end_mean": float(ends.mean()), "end_max": float(ends.max()), "reached": float((ends < REACHED).mean()),
            "agent_coll": metrics.agent_collision_rate(positions, scene.radii()),
            "obstacle": metrics.obstacle_collision_rate(positions, headings, maps.WorldRaster.from_scene(scene), size, size)}


def parse_options(pairs: list[str]) -> dict:
    options = {}
    for pair in pairs:
        name, _, value = pair.partition("=")
        if not value:
            raise SystemExit(f"--option: expected name=value, got {pair!r}")
        options[name] = {"true": True, "false": False}.get(value.lower(), value)
        for cast in (int, float):
            try:
                options[name] = cast(value)
                break
            except ValueError:
                pass
    return options


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--option", action="append", default=[], help="TRACE planner option name=value")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--no-orca", action="store_true")
    args = p.parse_args(argv)
    import torch
    torch.set_num_threads(args.threads)
    options = parse_options(args.option)
    print(f"TRACE options: {options or 'defaults'}")
    print("| scene | planner | seeds | end mean (m) | end max (m) | reached | agent coll | obstacle | s per plan |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, make in (("demo", default_scene), ("crossing-20", crossing_scene)):
        for planner in ("trace",) + (() if args.no_orca else ("orca",)):
            rows, times = [], []
            for seed in range(args.seeds if planner == "trace" else 1):  # ORCA is deterministic
                scene = dataclasses.replace(make(), seed=seed)
                t0 = time.perf_counter()
                result = plan(scene, planner, planner_options=options if planner == "trace" else None)
                times.append(time.perf_counter() - t0)
                rows.append(scores(scene, result.plan_positions, result.plan_headings))
            m = {k: np.mean([r[k] for r in rows]) for k in rows[0]}
            print(f"| {name} | {planner} | {len(rows)} | {m['end_mean']:.2f} | {m['end_max']:.2f} | {m['reached']:.2f} | "
                  f"{m['agent_coll']:.2f} | {m['obstacle']:.3f} | {np.mean(times):.1f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
