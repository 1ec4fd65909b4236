"""TRACE planning speed: a 20-agent scene, 20 samples per agent, waypoint + obstacle + agent guidance.

Prints wall time and peak memory (RSS) per setting, each in a fresh subprocess so peaks do not mix:
the bundled model with the faithful 100-step sampler and the fast strided ones (the solvers of
`trace.sampler`), the whole 20 s scene (9 plans, replanning every 2 s; also with each replan warm-started
from the previous plan in fewer steps, planner option `warm_steps`), and the faithful
architecture (ResNet-18 map branch, base-32 U-Net; random weights, timing only). The load average is
printed at the start and after each setting: times measured while the machine is busy are upper bounds;
the process's CPU time beside them depends less on the load (on idle cores the wall time is at least CPU
time / threads).

    python bench/bench_trace.py [--threads 2] [--steps-fast 10] [--repeat 2] [--all] [--only "NAME;NAME"] [--weights W]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SAMPLER_FIELDS = ("solver", "eta", "guidance_scale", "warm_steps")  # TRACE planner options a setting may set


def bench_scene(duration: float = 5.2):
    """Two crossing streams of 10 agents and two obstacles; 5.2 s = one plan, longer = replanning every 2 s."""
    import numpy as np
    from trace_pace_addon.scene import CrowdScene

    rng = np.random.default_rng(0)
    agents = []
    for i in range(20):
        side = i % 2
        y = -6 + 12 * (i // 2) / 9 + rng.uniform(-0.2, 0.2)
        x0, x1 = (-8.0, 8.0) if side == 0 else (8.0, -8.0)
        agents.append({"id": f"p{i}", "position": [x0 + rng.uniform(-1, 1), y], "heading": 0.0 if side == 0 else np.pi,
                       "speed": float(rng.uniform(1.0, 1.5)),
                       "waypoints": [{"position": [x1, float(y + rng.uniform(-2, 2))]}]})
    obstacles = [{"polygon": [[-1.5, -1.0], [1.5, -1.0], [1.5, 1.0], [-1.5, 1.0]]},
                 {"polygon": [[3.0, 4.0], [5.0, 4.0], [4.0, 6.0]]}]
    return CrowdScene.from_dict({"version": 1, "duration": duration, "seed": 0, "agents": agents, "obstacles": obstacles})


def run_one(setting: dict) -> dict:
    """In this process: plan the bench scene once to warm up, then `repeat` timed plans."""
    import resource
    import tempfile

    import numpy as np

    import torch
    from trace_pace_addon.loop import run
    from trace_pace_addon.pipeline import make_planner
    from trace_pace_addon.plan_follower import PlanFollower

    torch.set_num_threads(setting["threads"])
    weights = setting.get("weights")
    if setting.get("faithful_architecture"):
        from trace_pace_addon.trace.config import ModelConfig, TraceConfig
        from trace_pace_addon.trace.diffusion import Normaliser
        from trace_pace_addon.trace.model import TraceModel
        bundled = TraceConfig.from_json(REPO / "assets" / "trace" / "config.json")
        cfg = TraceConfig(model=ModelConfig(), norm_add=bundled.norm_add, norm_div=bundled.norm_div)
        tmp = Path(tempfile.mkdtemp())
        torch.save(TraceModel(cfg.model, Normaliser.from_lists(cfg.norm_add, cfg.norm_div)).state_dict(), tmp / "trace.pt")
        cfg.to_json(tmp / "config.json")
        weights = tmp / "trace.pt"
    scene = bench_scene(setting.get("duration", 5.2))
    options = {"samples": 20, "steps": setting["steps"], "guidance_mode": setting.get("mode", "clean"),
               "through_denoiser": setting.get("through_denoiser", True), "selection": setting.get("selection", "joint"),
               **{k: setting[k] for k in SAMPLER_FIELDS if k in setting}}

    def plan_once(scene, **extra):
        return run(scene, make_planner("trace", {**options, "weights": weights, **extra}), PlanFollower())

    plan_once(bench_scene(), steps=2)  # warm-up (model load, allocator)
    times, cpu = [], []
    for _ in range(setting["repeat"]):
        t0, c0 = time.perf_counter(), time.process_time()
        pos = plan_once(scene).plan_positions
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {**setting, "seconds": min(times), "all_seconds": times, "cpu_seconds": cpu[int(np.argmin(times))], "peak_rss_mb": peak_mb, "shape": list(pos.shape)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--steps-fast", type=int, default=10)
    p.add_argument("--repeat", type=int, default=2)
    p.add_argument("--skip-faithful-architecture", action="store_true")
    p.add_argument("--all", action="store_true", help="also the faithful architecture at 100 steps (minutes)")
    p.add_argument("--only", help="semicolon-separated setting names to run (default: all)")
    p.add_argument("--weights", help="plan with these TRACE weights (a config.json beside them) instead of the "
                                     "bundled ones, e.g. a larger model's (the names still say 'bundled')")
    p.add_argument("--one", help=argparse.SUPPRESS)  # internal: run one JSON setting in this process
    args = p.parse_args(argv)
    if args.one:
        print(json.dumps(run_one(json.loads(args.one))))
        return 0
    old = {"solver": "ddpm", "eta": 1.0, "guidance_scale": 1.0}  # the strided DDPM sampler before the few-step one
    settings = [{"name": "bundled, fast", "steps": args.steps_fast},
                {"name": "bundled, fast, old sampler", "steps": args.steps_fast, **old},
                {"name": "bundled, fast, one index per scene", "steps": args.steps_fast, "selection": "scene"},
                {"name": "bundled, fast, x0 gradient", "steps": args.steps_fast, "through_denoiser": False},
                {"name": "bundled, fastest", "steps": 5},
                {"name": "bundled, fastest, x0 gradient", "steps": 5, "through_denoiser": False},
                {"name": "bundled, faithful 100 steps", "steps": 100, "repeat": 1},
                {"name": "whole 20 s scene, fast", "steps": args.steps_fast, "duration": 20.0, "repeat": 1},
                {"name": "whole 20 s scene, 1 thread", "steps": args.steps_fast, "duration": 20.0, "repeat": 1,
                 "threads": 1},
                {"name": "whole 20 s scene, fastest", "steps": 5, "duration": 20.0, "repeat": 1},
                {"name": "whole 20 s scene, warm start 5", "steps": args.steps_fast, "duration": 20.0, "repeat": 1,
                 "warm_steps": 5},
                {"name": "whole 20 s scene, warm start 4", "steps": args.steps_fast, "duration": 20.0, "repeat": 1,
                 "warm_steps": 4}]
    if not args.skip_faithful_architecture:
        settings.append({"name": "faithful architecture, fast", "steps": args.steps_fast, "faithful_architecture": True,
                         "repeat": 1})
        if args.all:
            settings.append({"name": "faithful architecture, 100 steps", "steps": 100, "faithful_architecture": True,
                             "repeat": 1})
    if args.only:
        wanted = {n.strip() for n in args.only.split(";")}
        settings = [s for s in settings if s["name"] in wanted]
    print(f"TRACE plan: 20 agents x 20 samples, waypoint + obstacle + agent guidance, {args.threads} threads, "
          f"load average at start {os.getloadavg()[0]:.2f}")
    for s in settings:
        s = {"threads": args.threads, "repeat": args.repeat, **s}
        if args.weights and not s.get("faithful_architecture"):
            s["weights"] = str(Path(args.weights).resolve())
        out = subprocess.run([sys.executable, __file__, "--one", json.dumps(s)], capture_output=True, text=True, cwd=REPO)
        if out.returncode:
            print(f"{s['name']}: failed\n{out.stderr[-2000:]}")
            continue
        r = json.loads(out.stdout.strip().splitlines()[-1])
        print(f"{r['name']:34s} steps {r['steps']:3d}, {r['threads']} thread(s): {r['seconds']:7.2f} s per scene "
              f"({r['seconds'] / 20:.3f} s per agent), CPU {r.get('cpu_seconds', float('nan')):.2f} s, "
              f"peak RSS {r['peak_rss_mb']:.0f} MB, "
              f"load average {os.getloadavg()[0]:.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
