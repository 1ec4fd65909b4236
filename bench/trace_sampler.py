"""TRACE few-step samplers against the 100-step reference: quality and diversity on the same ORCA-Maps scenes.

For each sampler setting (solver:steps[:eta], see `trace.sampler.SamplerOptions`), on the same held-out
ORCA-Maps test scenes (Table 1 protocol of `trace.evaluate`: 20 samples, one open-loop plan per scene,
scored over 5 s, one sample index per scene with coupled losses):
- quality with all three guidances (waypoint + obstacle + agent): waypoint error (m), obstacle and agent
  collision rates (disks, as the paper scores them; the old footprint-box obstacle score beside), for TRACE
  (clean guidance + filtering), and optionally TRACE-Noisy and TRACE-Filter;
- diversity: spread = mean distance of an agent's samples at 4 s to their mean, unguided ("free") and
  under all three guidances ("guided"), in metres;
- wall time per scene of the guided row (the scenes have ~5 agents; see bench_trace.py for 20 agents).

    python bench/trace_sampler.py [--scenes 15] [--settings ddpm:10,ddpm:100,ddim:10:0] [--rows clean,noisy]
                                  [--threads 1] [--out docs/results/trace_sampler.md]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from trace_pace_addon.progress import Progress  # noqa: E402
from trace_pace_addon.evaluation import trace_problems as E  # noqa: E402
from trace_pace_addon.trace.diffusion import Schedule  # noqa: E402
from trace_pace_addon.trace.planner import load_model  # noqa: E402
from trace_pace_addon.trace.sampler import SamplerOptions  # noqa: E402

ALL_THREE = {"waypoint", "obstacle", "agent"}
SPREAD_STEP = 40  # samples include the current position: index 40 = 4 s ahead
MODES = {"clean": "TRACE", "noisy": "TRACE-Noisy", "filter": "TRACE-Filter"}


@dataclass
class Setting:
    solver: str
    steps: int
    eta: float
    guidance_scale: float
    through_denoiser: bool

    @classmethod
    def parse(cls, text: str) -> "Setting":
        """solver:steps[:eta[:guidance_scale[:x0]]], e.g. ddpm:10, ddim:10:0:0.5:x0 (x0 = the clean-guidance
        gradient on x0 only, no pass back through the network)"""
        parts = text.split(":") + [None] * 5
        return cls(parts[0], int(parts[1]), float(parts[2] or 1.0), float(parts[3] or 1.0), parts[4] != "x0")

    @property
    def label(self) -> str:
        eta = "" if self.solver == "ddpm" else f", eta {self.eta:g}"
        scale = f", guidance x {self.guidance_scale:g}" if self.guidance_scale != 1 else ""
        x0 = ", x0-only gradient" if not self.through_denoiser else ""
        return f"{self.solver}{eta}, {self.steps} steps{scale}{x0}"


def spread(samples: list[np.ndarray]) -> float:
    """Mean over agents of the mean distance of their samples at 4 s to the samples' mean."""
    out = []
    for s in samples:
        at = s[:, :, SPREAD_STEP]  # (N, S, 2)
        out.append(np.linalg.norm(at - at.mean(1, keepdims=True), axis=-1).mean(1))
    return float(np.mean(np.concatenate(out)))


def measure(model, cfg, scenes, setting: Setting, modes: list[str], args) -> dict:
    schedule = Schedule.from_config(cfg.diffusion, setting.steps)
    weights = E.guidance_weights(args.guidance_weights, setting.steps)
    opts = SamplerOptions(samples=args.samples, steps=setting.steps, solver=setting.solver, eta=setting.eta,
                          noisy_scale=args.noisy_scale, noisy_factor=args.noisy_factor, guidance_scale=setting.guidance_scale,
                          through_denoiser=setting.through_denoiser)
    quiet = Progress()
    out = {}
    free = E.run_row(model, schedule, scenes, set(), "none", opts, weights, args.seed, quiet)
    out["spread_free"] = spread(free.samples)
    for mode in modes:
        t0 = time.perf_counter()
        r = E.run_row(model, schedule, scenes, ALL_THREE, mode, opts, weights, args.seed, quiet)
        seconds = (time.perf_counter() - t0) / len(scenes)
        out[mode] = {**E.score(scenes, r.positions, r.headings, ALL_THREE), "spread": spread(r.samples),
                     "seconds": seconds}
    return out


PAPER = {"clean": (0.211, 0.021, 0.009), "noisy": (0.236, 0.022, 0.017), "filter": (0.527, 0.023, 0.096)}


def table(results: list[tuple[Setting, dict]], modes: list[str]) -> list[str]:
    lines = ["| method | sampler | waypoint err (m) | obstacle coll (disk) | agent coll (disk) | obstacle coll (box, old) "
             "| spread free (m) | spread guided (m) | EMD speed / lon / lat | s per scene |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for mode in modes:
        for setting, r in results:
            m = r[mode]
            lines.append(f"| {MODES[mode]} | {setting.label} | {m['guide_err']:.3f} | {m['obstacle_disk']:.3f} | "
                         f"{m['agent_disk']:.3f} | {m['obstacle']:.3f} | {r['spread_free']:.3f} | {m['spread']:.3f} | "
                         f"{m['emd_speed']:.3f} / {m['emd_lon']:.3f} / {m['emd_lat']:.3f} | {m['seconds']:.2f} |")
        wp, obs, ag = PAPER[mode]
        lines.append(f"| {MODES[mode]} | paper (Table 1, 100 steps) | {wp:.3f} | {obs:.3f} | {ag:.3f} | - | - | - | - | - |")
    return lines


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=15)
    p.add_argument("--samples", type=int, default=20)
    p.add_argument("--settings", default="ddpm:10,ddpm:100")
    p.add_argument("--rows", default="clean", help="comma-separated: clean,noisy,filter")
    p.add_argument("--noisy-scale", default="x0", choices=("x0", "variance", "none"),
                   help="noisy guidance step (SamplerOptions.noisy_scale); the released code: none")
    p.add_argument("--noisy-factor", type=float, default=0.1, help="the released code: 1")
    p.add_argument("--weights")
    p.add_argument("--cache", default=str(REPO / "cache" / "samples_orca_maps_test.npz"))
    p.add_argument("--orca-scenes", default=str(REPO / "cache" / "orca_maps" / "scenes_test.npz"))
    p.add_argument("--guidance-weights")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", help="also write the table to this markdown file")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    modes = [m.strip() for m in args.rows.split(",")]
    model, cfg = load_model(args.weights)
    scenes = E.with_obstacles(E.load_eval_scenes(Path(args.cache), args.scenes), Path(args.orca_scenes))
    agents = sum(len(s.gt) for s in scenes)
    print(f"{len(scenes)} ORCA-Maps test scenes ({agents} agents), {args.samples} samples, {args.threads} thread(s), "
          f"load average at start {os.getloadavg()[0]:.2f}", flush=True)
    results = []
    for text in args.settings.split(","):
        setting = Setting.parse(text)
        r = measure(model, cfg, scenes, setting, modes, args)
        results.append((setting, r))
        for mode in modes:
            m = r[mode]
            print(f"{MODES[mode]:12s} {setting.label:28s} wp {m['guide_err']:.3f} obs {m['obstacle_disk']:.3f} "
                  f"(box {m['obstacle']:.3f}) agent {m['agent_disk']:.3f} spread free {r['spread_free']:.3f} guided {m['spread']:.3f} "
                  f"emd {m['emd_speed']:.3f}/{m['emd_lon']:.3f}/{m['emd_lat']:.3f} {m['seconds']:.2f} s/scene", flush=True)
    lines = table(results, modes)
    print("\n".join(lines))
    print(f"load average at end {os.getloadavg()[0]:.2f}")
    if args.out:
        command = "python bench/trace_sampler.py " + " ".join(argv if argv is not None else sys.argv[1:])
        Path(args.out).write_text("\n".join(lines) + f"\n\nCommand: `{command}`\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
