"""`python -m trace_pace_addon ...`: the engine's command line.

User mistakes (bad scene, missing file, missing weights) print one line and exit 2; no traceback.
Subcommands owned by a stage (data, train, eval, motion) hand their arguments to that stage's main().
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Optional

from .clearance import PHYSICS_CLEARANCE
from .progress import Cancelled, Progress, TerminalProgress, terminal_progress  # noqa: F401 (TerminalProgress: its old import path)

REPO_ROOT = Path(__file__).resolve().parents[1]


def planner_options(args) -> dict:
    """The TRACE options given on a command line (see add_trace_options), as the TracePlanner's options dict."""
    options = {}
    for key in ("samples", "guidance_weight_cfg", "steps", "guidance_mode", "selection", "weights", "solver", "eta",
                "guidance_scale", "warm_steps"):
        value = getattr(args, key, None)
        if value is not None:
            options[key] = value
    if args.guidance_grad is not None:
        options["through_denoiser"] = args.guidance_grad == "denoiser"
    if getattr(args, "value_guidance", None) is not None:
        options["value_guidance"] = args.value_guidance
    return options


def _add_planning_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scene", help="CrowdScene JSON file")
    p.add_argument("--planner", choices=("orca", "trace"), default="orca")
    p.add_argument("--out", required=True, help="CrowdResult .npz to write")
    p.add_argument("--plot", help="also draw a top-down PNG of obstacles, plans and waypoints")
    p.add_argument("--seed", type=int, help="override the scene's seed")
    p.add_argument("--from-result", help="with --only: an earlier result of this scene")
    p.add_argument("--only", action="append", help="re-plan only these agents (ids, comma separated, or the option "
                   "repeated); the others keep their paths (and motion) from --from-result and are avoided there")
    _add_files_arg(p)
    add_trace_options(p)


def _add_files_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--allow-outside-files", action="store_true",
                   help="let the scene use files outside its own folder (terrain meshes, heightfields)")


def _number(ok, wanted: str):
    """An argparse type: a float for which ok(value); argparse names the flag in the error."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not ok(value):
            raise argparse.ArgumentTypeError(f"must be {wanted}, got {text}")
        return value
    return parse


def add_trace_options(p: argparse.ArgumentParser) -> None:
    """TRACE sampling options, shared by `plan`/`animate` and the worker process."""
    trace = p.add_argument_group("TRACE options (with --planner trace)")
    trace.add_argument("--samples", type=int, help="samples per agent (default 20)")
    trace.add_argument("--cfg-weight", dest="guidance_weight_cfg", type=float,
                       help="classifier-free weight w (0 = conditional only)")
    trace.add_argument("--steps", type=int, help="denoising steps (100 = faithful; fewer = strided, faster)")
    trace.add_argument("--solver", choices=("auto", "ddpm", "ddim", "dpm2m"),
                       help="the denoising update: auto (default) = DDPM at 100 steps, DDIM with eta 0.5 below; "
                            "ddpm = the reference's ancestral sampler; ddim; dpm2m = DPM-Solver++(2M)")
    trace.add_argument("--eta", type=_number(lambda v: 0.0 <= v <= 1.0, "in [0, 1]"),
                       help="the solver's stochasticity in [0, 1] (0 = deterministic; ddim 1 = ddpm; default: "
                            "0.5 with --solver auto below 100 steps, else 1)")
    trace.add_argument("--guidance-scale", type=_number(lambda v: 0.0 <= v < float("inf"), "a finite number >= 0"),
                       help="clean guidance: the gradient step per denoising step (1 = the reference's; "
                            "default 0.5 below 100 steps, 1 at 100)")
    trace.add_argument("--warm-steps", type=int,
                       help="replans (every 2 s) start from the previous plan's samples, noised, and run only the "
                            "last N denoising steps: faster (default: every plan from noise in all the steps)")
    trace.add_argument("--guidance-mode", choices=("clean", "noisy", "filter", "none"))
    trace.add_argument("--guidance-grad", choices=("denoiser", "x0"),
                       help="clean guidance gradient through the denoiser (faithful) or on x0 only (faster)")
    trace.add_argument("--selection", choices=("joint", "scene"),
                       help="with agent avoidance or groups: choose each agent's sample jointly (default) or one "
                            "sample index for the whole scene (the paper's filter)")
    trace.add_argument("--weights", help="TRACE weights file (default: the bundled model in assets/trace)")
    trace.add_argument("--value-guidance", action=argparse.BooleanOptionalAction, default=None,
                       help="guide TRACE by the physics tracker's task value too (assets/pace/value.pt; weight "
                            "'value' in the scene's guidance weights); on by default with --motion physics on a "
                            "scene with terrain (the value knows the ground, not obstacles or agents)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m trace_pace_addon",
                                     description="Trace & Pace crowd engine: plan, animate and export pedestrian crowds.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("validate", help="check a CrowdScene JSON file and say what is wrong with it")
    p.add_argument("scene")
    _add_files_arg(p)

    p = sub.add_parser("plan", help="plan every agent's path (ORCA baseline or TRACE)")
    _add_planning_args(p)

    p = sub.add_parser("animate", help="plan, then generate full-body motion (optionally write USD)")
    _add_planning_args(p)
    p.add_argument("--motion", choices=("kinematic", "physics"), default="kinematic",
                   help="kinematic: motion matching; physics: simulated humanoids in MuJoCo (PACER)")
    p.add_argument("--policy", default=None, help="physics tracker weights (default assets/pace/tracker.pt)")
    p.add_argument("--clearance", type=float, default=PHYSICS_CLEARANCE,
                   help=f"physics: plan as if every agent's disc were at least this wide (m, default "
                        f"{PHYSICS_CLEARANCE:g}: simulated bodies swing their arms; 0 = the scene's radii)")
    p.add_argument("--speed-cap", type=float, default=None,
                   help="physics: retime every plan along its path to at most this speed (m/s; default: the tracker's "
                        "training top speed, 2.0 for the bundled one; 0 = no cap)")
    p.add_argument("--usd", help="also write the crowd as UsdSkel (.usd, .usda or .usdc)")
    p.add_argument("--instanced", action="store_true", help="USD: one prototype per body shape, instanced agents")

    p = sub.add_parser("demo", help="the built-in default scene end to end: plan, animate, plot, USD")
    p.add_argument("--out", default="demo_out", help="output folder")
    p.add_argument("--planner", choices=("orca", "trace"), default="trace",
                   help="planner for the animated crowd (default: TRACE with the bundled weights); the other "
                        "one is planned too, for comparison")
    p.add_argument("--no-physics", action="store_true",
                   help="skip the closed loop with physics-simulated humanoids (result_physics.npz, "
                        "crowd_physics.usdc, preview_physics.png)")
    p.add_argument("--speed-cap", type=float, default=None,
                   help="physics: retime every plan along its path to at most this speed (m/s; default: the tracker's "
                        "training top speed, 2.0 for the bundled one; 0 = no cap)")

    for name, helptext in (("data", "generate datasets and training-sample caches"),
                           ("train", "train a model (train trace --config FILE)"),
                           ("eval", "evaluate (eval trace --table orca|real, eval orca)"),
                           ("motion", "motion database tools (motion build-db ...)"),
                           ("assets", "check the bundled assets' checksums (assets --check | --update-checksums)")):
        p = sub.add_parser(name, help=helptext, add_help=False)
        p.add_argument("rest", nargs=argparse.REMAINDER)
    return parser


def _progress() -> Progress:
    return terminal_progress()


def _load_scene(path: str, seed: Optional[int], allow_outside_files: bool = False):
    from .scene import CrowdScene, check_seed
    scene = CrowdScene.from_json(path, allow_outside_files=allow_outside_files)
    if seed is not None:
        scene.seed = check_seed(seed, "--seed")
    return scene


def _cmd_plan(args, motion: Optional[str]) -> int:
    from .pipeline import PipelineError, run_pipeline, write_usd
    from .result import atomic_output
    from .worker import check_outputs
    check_outputs(argparse.Namespace(out=args.out, usd=getattr(args, "usd", None)))  # before any work
    scene = _load_scene(args.scene, args.seed, args.allow_outside_files)
    if bool(args.only) != bool(args.from_result):
        raise PipelineError("--only and --from-result go together (re-plan some agents of an earlier result)")
    if args.only:
        from .locked import replan
        from .result import CrowdResult
        from .worker import parse_ids
        only = parse_ids(args.only, scene.agent_ids)
        result = replan(scene, CrowdResult.load(args.from_result), only, args.planner, motion or "none", _progress(),
                        planner_options(args) or None)
        print(f"planned again: {', '.join(only)}; the other agents kept from {args.from_result}")
    else:
        result = run_pipeline(scene, args.planner, motion, _progress(), planner_options(args),
                              policy=getattr(args, "policy", None),
                              clearance=getattr(args, "clearance", PHYSICS_CLEARANCE),
                              speed_cap=getattr(args, "speed_cap", None))
    out = Path(args.out)
    with atomic_output(out, "--out") as staged:  # --out last: a failed USD leaves both earlier files as they were
        result.save(staged, atomic=False)
        if getattr(args, "usd", None):
            write_usd(result, args.usd, instanced=args.instanced)
    print(f"wrote {out} ({result.num_agents} agents, {result.plan_positions.shape[1]} plan steps"
          + (f", {result.motion['root_positions'].shape[1]} motion frames" if result.has_motion else "") + ")")
    if motion == "physics":
        from .pace.follow import physics_summary
        print("\n".join(physics_summary(result.extras, result.agent_ids)))
    from .result_summary import summary_lines
    print("\n".join(summary_lines(result, scene)))
    if getattr(args, "usd", None):
        print(f"wrote {args.usd}")
    if args.plot:
        from .plot import plot_scene
        plot_scene(scene, result, args.plot)  # atomic: renamed into place when complete
        print(f"wrote {args.plot}")
    return 0


def _plan_summary(scene, result) -> str:
    """Distance of each plan's end to its agent's last waypoint, and the agent collision rate."""
    import numpy as np
    from .metrics import agent_collision_rate
    ends = [np.linalg.norm(result.plan_positions[i, -1] - a.waypoints[-1].position)
            for i, a in enumerate(scene.agents) if a.waypoints]
    return (f"end-to-last-waypoint mean {np.mean(ends):.2f} m, max {np.max(ends):.2f} m; "
            f"agent collision rate {agent_collision_rate(result.plan_positions, scene.radii()):.2f}")


def _cmd_demo(args) -> int:
    from .pipeline import default_scene, plan, run_pipeline, write_usd
    from .plot import plot_scene
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    scene = default_scene()
    scene.to_json(out / "scene.json")
    print(f"demo: {len(scene.agents)} agents, planner {args.planner}, kinematic motion")
    result = run_pipeline(scene, args.planner, "kinematic", _progress())
    result.save(out / "result.npz")
    plot_scene(scene, result, out / "plan.png")
    write_usd(result, out / "crowd.usdc")
    written = ["scene.json", "result.npz", "plan.png", "crowd.usdc"]
    print(f"{args.planner}: {_plan_summary(scene, result)}")
    other = "trace" if args.planner == "orca" else "orca"
    if other == "orca" or (REPO_ROOT / "assets" / "trace" / "trace.pt").is_file():
        # The other planner on the same scene, for comparison (plans only).
        compared = plan(scene, other, _progress())
        plot_scene(scene, compared, out / f"plan_{other}.png")
        written.append(f"plan_{other}.png")
        print(f"{other}: {_plan_summary(scene, compared)}")
    if not args.no_physics:
        written += _demo_physics(scene, args.planner, out, args.speed_cap)
    for name in written:
        print(f"wrote {out / name}")
    return 0


def _demo_physics(scene, planner: str, out: Path, speed_cap: Optional[float] = None) -> list[str]:
    """The full system on the demo scene: the planner replans every 2 s from the simulated humanoids."""
    import time

    from .pace.follow import physics_summary
    from .pipeline import run_pipeline, write_usd
    from .plot import plot_motion_preview
    start = time.perf_counter()
    result = run_pipeline(scene, planner, "physics", _progress(), speed_cap=speed_cap)
    simulated = time.perf_counter()
    result.save(out / "result_physics.npz")
    write_usd(result, out / "crowd_physics.usdc")
    written = time.perf_counter()
    plot_motion_preview(scene, result, out / "preview_physics.png")
    print(f"{planner} + physics (closed loop): {_plan_summary(scene, result)}")
    print("\n".join(physics_summary(result.extras, result.agent_ids)))
    print(f"closed loop {simulated - start:.1f} s, writing {written - simulated:.1f} s")
    return ["result_physics.npz", "crowd_physics.usdc", "preview_physics.png"]


def _delegate(command: str, rest: list[str]) -> int:
    if command == "data":
        from .data.cli import main
        return main(rest) or 0
    if command == "motion":
        if not rest or rest[0] != "build-db":
            print("usage: python -m trace_pace_addon motion build-db [--mocap DIR] [--out FILE]", file=sys.stderr)
            return 2
        from .motion.database import main
        return main(rest[1:]) or 0
    if command == "assets":
        from .assets_check import main
        return main(rest)
    target, rest = (rest[0], rest[1:]) if rest else ("", [])
    if command == "train" and target == "trace":
        from .trace.train import main
        return main(rest) or 0
    if command == "train" and target == "pace-value":
        from .pace.value import main
        return main(rest) or 0
    if command == "train" and target == "pace-style":
        from .pace.style import main
        return main(rest) or 0
    if command == "train" and target == "pace":
        from .pace.train import main
        return main(rest) or 0
    if command == "train" and target == "pace-student":
        from .pace.student import main
        return main(rest) or 0
    if command == "eval":
        from .evaluation.cli import main
        return main(target, rest)
    print("usage: python -m trace_pace_addon train trace|pace|pace-student --config FILE | pace-value|pace-style --out FILE",
          file=sys.stderr)
    return 2


def _user_errors() -> tuple:
    """Errors that mean bad input or a missing file, not a bug: reported in one line."""
    from .pipeline import PipelineError
    from .result import ResultError
    from .scene import SceneError
    return (SceneError, ResultError, PipelineError, FileNotFoundError, NotADirectoryError, PermissionError)


DELEGATED = ("data", "train", "eval", "motion", "assets")


def main(argv: Optional[list[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # Stage-owned commands parse their own options (argparse.REMAINDER drops a leading "--help").
    args = None if argv and argv[0] in DELEGATED else build_parser().parse_args(argv)
    try:
        if args is None:
            return _delegate(argv[0], argv[1:])
        if args.command == "validate":
            scene = _load_scene(args.scene, None, args.allow_outside_files)
            print(f"{args.scene}: valid ({len(scene.agents)} agents, {len(scene.obstacles)} obstacles, "
                  f"{len(scene.groups)} groups, {scene.duration:g} s)")
            return 0
        if args.command == "plan":
            return _cmd_plan(args, None)
        if args.command == "animate":
            return _cmd_plan(args, args.motion)
        return _cmd_demo(args)
    except Cancelled:
        print("cancelled", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except _user_errors() as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # never a traceback for plan / animate / validate / demo (TRACE_PACE_TRACEBACK=1 shows it)
        if args is None or os.environ.get("TRACE_PACE_TRACEBACK"):
            raise
        print(f"error: {type(e).__name__}: {str(e)[:300]} (a damaged file or a bug; run with TRACE_PACE_TRACEBACK=1 "
              "for details)", file=sys.stderr)
        return 1
