"""Authored-style scenes (bench/scenes/*.json) planned with ORCA and TRACE, scored the same way (issue 12).

Each scene is loaded with `CrowdScene.from_json` and planned through `pipeline.plan` (the replanning loop
and the product's default planner options); scores are `bench.authored_scores` on the executed paths.
Prints one markdown table and, with --out, writes it into a results file (replacing the section between
the "<!-- table: LABEL -->" markers, so a before/after pair can live in one file).

    python bench/trace_authored.py [--scenes exit_flows,doorway,demo] [--planners trace,orca] [--seed N] [--threads 1]
                                   [--option name=value ...] [--weight name=value ...] [--out docs/results/trace_authored.md --label after]
"""
from __future__ import annotations

import argparse
import dataclasses
import re
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.authored_scores import SceneScores, score  # noqa: E402
from trace_pace_addon.pipeline import PLANNERS, default_scene, plan  # noqa: E402
from trace_pace_addon.scene import GUIDANCE_WEIGHT_NAMES, CrowdScene  # noqa: E402

SCENES = REPO / "bench" / "scenes"
HEADER = ("| scene | planner | waypoints | finals | intermediate | timed | collisions | clearance (m) | "
          "group spread (m) | arrive mean / max (s) | end (m) | top speed (m/s) | wall (s) |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|")


DEMO = "demo"  # not a file: the built-in demo scene (`pipeline.default_scene`, what `make demo` plans)


def scene_names() -> list[str]:
    return sorted(p.stem for p in SCENES.glob("*.json"))


def load_scene(name: str) -> CrowdScene:
    return default_scene() if name == DEMO else CrowdScene.from_json(SCENES / f"{name}.json")


def parse_options(pairs: list[str]) -> dict:
    """name=value pairs; values become bool, int or float where they read as one."""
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


def run_scene(name: str, planner: str, options: dict, seed: int | None = None,
              weights: dict | None = None) -> SceneScores:
    scene = load_scene(name)
    if seed is not None:  # another draw of the same scene: one run moves a scene by a waypoint or a pair
        scene = dataclasses.replace(scene, seed=seed)
    if weights:  # guidance weights over the scene's own (the 100-step scale, as a scene gives them)
        scene = dataclasses.replace(scene, guidance=dataclasses.replace(
            scene.guidance, weights={**scene.guidance.weights, **weights}))
    t0 = time.perf_counter()
    result = plan(scene, planner, planner_options=options if planner == "trace" else None)
    wall = time.perf_counter() - t0
    return score(scene, result.plan_positions, result.plan_dt, wall)


def row(name: str, planner: str, s: SceneScores) -> str:
    frac = lambda a, b: f"{a}/{b}" if b else "-"
    spread = "-" if s.group_spread != s.group_spread else f"{s.group_spread:.2f}"
    clearance = "-" if s.clearance == float("inf") else f"{s.clearance:.2f}" + (f" ({s.obstacle_hits} in)" if s.obstacle_hits else "")
    arrive = "-" if s.arrive_mean != s.arrive_mean else f"{s.arrive_mean:.1f} / {s.arrive_max:.1f}"
    return (f"| {name} | {planner} | {frac(s.waypoints, s.waypoints_total)} | {frac(s.finals, s.finals_total)} | "
            f"{frac(s.intermediate, s.intermediate_total)} | {frac(s.timed, s.timed_total)} | {s.collisions} | "
            f"{clearance} | {spread} | {arrive} | {s.end_mean:.2f} | {s.top_speed:.1f} | {s.wall:.1f} |")


def write_section(path: Path, label: str, text: str) -> None:
    """Put `text` between this label's markers in `path` (appended when the markers are not there yet)."""
    start, end = f"<!-- table: {label} -->", f"<!-- end table: {label} -->"
    block = f"{start}\n{text}\n{end}"
    old = path.read_text() if path.exists() else ""
    pattern = re.compile(re.escape(start) + ".*?" + re.escape(end), re.S)
    new = pattern.sub(lambda _: block, old) if pattern.search(old) else old.rstrip() + ("\n\n" if old else "") + block + "\n"
    path.write_text(new)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", default=",".join(scene_names()),
                   help=f"comma-separated scene names (bench/scenes/*.json; '{DEMO}': the built-in demo scene)")
    p.add_argument("--planners", default="orca,trace", help="comma-separated, from " + ", ".join(PLANNERS))
    p.add_argument("--option", action="append", default=[], help="TRACE planner option name=value")
    p.add_argument("--seed", type=int, help="plan with this seed instead of each scene's own")
    p.add_argument("--weight", action="append", default=[],
                   help="guidance weight name=value over each scene's (e.g. obstacle_avoidance=100)")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--out", type=Path, help="results file to write the table into")
    p.add_argument("--label", default="latest", help="which table of --out to replace")
    args = p.parse_args(argv)
    import torch
    torch.set_num_threads(args.threads)
    names = [n for n in args.scenes.split(",") if n]
    unknown = set(names) - set(scene_names()) - {DEMO}
    if unknown:
        raise SystemExit(f"--scenes: unknown {', '.join(sorted(unknown))} (have {', '.join(scene_names())}, {DEMO})")
    options = parse_options(args.option)
    weights = parse_options(args.weight)
    bad = set(weights) - set(GUIDANCE_WEIGHT_NAMES)
    if bad or not all(isinstance(v, (int, float)) for v in weights.values()):
        raise SystemExit(f"--weight: expected name=number with names from {', '.join(GUIDANCE_WEIGHT_NAMES)}")
    lines = [HEADER]
    print(HEADER, flush=True)
    for name in names:
        for planner in args.planners.split(","):
            lines.append(row(name, planner, run_scene(name, planner, options, args.seed, weights)))
            print(lines[-1], flush=True)
    if args.out:
        write_section(args.out, args.label, "\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
