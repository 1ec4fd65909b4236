"""Physics benchmark: real-time factor of a 30-humanoid crowd, and training samples per second.

    .venv/bin/python bench/bench_pace.py [--policy runs/pace_tracker/policy.pt] [--agents 30] [--seconds 10]

Real-time factor = simulated seconds / wall seconds of the physics loop (the kinematic reference and the
model build are printed apart). Training samples/s: one TrackingEnv of 32 humanoids with policy
inference, on one core (the training run uses one such env per core; its own rate is in progress.csv).
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from trace_pace_addon.pace.env import EnvConfig, TrackingEnv  # noqa: E402
from trace_pace_addon.pace.follow import follow_plans, load_tracker  # noqa: E402
from trace_pace_addon.pace.reference import random_paths, random_shapes  # noqa: E402


def crowd_rtf(policy_path, agents: int, seconds: float) -> None:
    rng = np.random.default_rng(0)
    starts = np.stack(np.meshgrid(np.arange(6) * 3.0, np.arange(int(np.ceil(agents / 6))) * 3.0), -1).reshape(-1, 2)
    paths, heads = zip(*(random_paths(rng, 1, seconds, max_speed=1.8, start=s) for s in starts[:agents]))
    paths, heads = np.concatenate(paths), np.concatenate(heads)
    out = follow_plans(paths, heads, 0.1, random_shapes(rng, agents), policy_path=policy_path)
    t = out["timings"]
    print(f"crowd of {agents}, {seconds:g} s: kinematic reference {t['reference']:.2f} s, build {t['build']:.2f} s, "
          f"physics {t['physics']:.2f} s -> real-time factor {seconds / t['physics']:.2f}x "
          f"(end to end {seconds / sum(t.values()):.2f}x); fell {int(out['fell'].sum())}")


def training_rate(policy_path, steps: int = 100, crowd: int = 0) -> None:
    env = TrackingEnv(EnvConfig(num_envs=32, clips_per_body=2, crowd=crowd))
    policy, meta = load_tracker(policy_path)
    env.assist = float(meta.get("run_assist", meta.get("assist", 0.0)))
    obs = env.reset()
    start = time.perf_counter()
    for _ in range(steps):
        with torch.no_grad():
            action = policy.act(torch.from_numpy(obs)).numpy()
        obs = env.step(action)[0]
    rate = steps * 32 / (time.perf_counter() - start)
    kind = f"in crowds of {crowd}, colliding" if crowd else "alone"
    print(f"training env, 32 humanoids {kind}, one core: {rate:.0f} samples/s (with policy inference, no update)")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", default=None)
    p.add_argument("--agents", type=int, default=30)
    p.add_argument("--seconds", type=float, default=10.0)
    args = p.parse_args()
    torch.set_num_threads(1)
    crowd_rtf(args.policy, args.agents, args.seconds)
    training_rate(args.policy)
    training_rate(args.policy, crowd=8)  # the tracker run's crowd worker (configs/pace_tracker.json)


if __name__ == "__main__":
    main()
