"""The full system on the demo scene: wall time end to end, split into planning, simulation and writing.

    .venv/bin/python bench/bench_system.py [--planner trace|orca] [--threads 2]

TRACE (or ORCA) plans 5.2 s for everyone, the physics follower simulates 2 s, and so on to the scene's
12 s; then the CrowdResult and the USD file are written. Prints one line per stage.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from trace_pace_addon import pipeline  # noqa: E402
from trace_pace_addon.loop import run  # noqa: E402
from trace_pace_addon.pace.follow import PhysicsFollower, physics_summary  # noqa: E402


class Timed:
    """Wraps a planner or follower and adds up the seconds its calls take."""

    def __init__(self, inner, method: str):
        self.inner, self.method, self.seconds = inner, method, 0.0
        self.name = getattr(inner, "name", "")
        self.progress_share = getattr(inner, "progress_share", 0.0)

    def __getattr__(self, item):
        return getattr(self.inner, item)

    def _call(self, *args, **kwargs):
        start = time.perf_counter()
        try:
            return getattr(self.inner, self.method)(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - start

    def plan(self, *args, **kwargs):
        return self._call(*args, **kwargs)

    def follow(self, *args, **kwargs):
        return self._call(*args, **kwargs)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--planner", choices=("trace", "orca"), default="trace")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    scene = pipeline.default_scene()
    start = time.perf_counter()
    planner = Timed(pipeline.make_planner(args.planner, replanning=True), "plan")
    follower = Timed(PhysicsFollower(scene), "follow")
    result = run(scene, planner, follower, pipeline.REPLAN_EVERY)
    result.extras.update(follower.extras())
    looped = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        result.save(Path(tmp) / "r.npz")
        pipeline.write_usd(result, Path(tmp) / "crowd.usdc")
    done = time.perf_counter()
    print(f"demo scene, {len(scene.agents)} agents, {scene.duration:g} s, {args.planner} + physics, "
          f"{args.threads} torch threads")
    print(f"planning {planner.seconds:.2f} s, simulation {follower.seconds:.2f} s (real-time factor "
          f"{scene.duration / follower.seconds:.2f}x), writing {done - looped:.2f} s, end to end {done - start:.2f} s")
    print(physics_summary(result.extras, result.agent_ids)[0])


if __name__ == "__main__":
    main()
