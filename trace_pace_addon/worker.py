"""The engine as a worker process for the Blender add-on (or any client that speaks JSON lines).

    python -m trace_pace_addon.worker --scene SCENE.json --out RESULT.npz --planner orca|trace
        --motion none|kinematic|physics [--policy FILE] [--clearance M] [--speed-cap V] [--bodies] [--usd OUT.usdc [--instanced]]
        [--plan-from PLAN.npz [--only ID,ID]] [--samples N --seed S ...]
    python -m trace_pace_addon.worker --from-result IN.npz [--out RESULT.npz] [--bodies]
        [--usd OUT.usdc [--fps F] [--frame-start S]]

stdout carries one JSON object per line: {"progress": f, "message": m[, "eta": seconds left]} while working
(m names the plan and stage, e.g. "TRACE plan 2, 2.0 s: denoising step 3/10"), then
{"result": path} (exit 0), {"error": message} (exit 1) or {"cancelled": true} (exit 2). SIGTERM and SIGINT
cancel. Every output is written to a temporary file in its folder and renamed into place only when the
whole run has succeeded, so a cancelled, killed or failed run leaves the files that were at --out and
--usd exactly as they were (`--from-result X --out X` included). Output paths are checked before any work.
Scene files outside the scene's folder are refused unless --allow-outside-files.
`--bodies` adds what a bake needs that Blender cannot compute itself (no engine dependencies there): the
result's `bodies` (result.Bodies), every agent's rest joints (N, 24, 3) and skinned body mesh (N, V, 3) with
shared faces, joint indices and joint weights. A physics result also
gets extras `physics_summary` (the engine's summary lines) and `physics_event_kinds` (the names that
`physics_event_kind` indexes), so the add-on shows the outcome without importing the engine.
`--plan-from` gives motion to the plans of an earlier result of the same scene instead of planning again
(kinematic motion: the open loop); with `--only a,b` it re-plans (and animates, with --motion kinematic)
only agents a and b, the others keeping their paths and motion from PLAN.npz and avoided there
(`locked.replan`). `--fps` resamples the motion written to USD to a scene's frame rate and
`--frame-start` numbers its frames from the scene's first frame, as the Blender bake does.
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
import traceback
from contextlib import nullcontext
from pathlib import Path
from typing import Optional

import numpy as np

from .cli import add_trace_options, planner_options
from .clearance import PHYSICS_CLEARANCE
from .progress import Cancelled, Clock, Progress

EXIT_OK, EXIT_FAILED, EXIT_CANCELLED = 0, 1, 2


class _ArgumentError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # report bad arguments as a JSON error, not argparse's usage text + exit 2
        raise _ArgumentError(message)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m trace_pace_addon.worker", description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--scene", help="CrowdScene JSON to plan (and animate)")
    src.add_argument("--from-result", help="an existing CrowdResult .npz (add bodies or write USD)")
    p.add_argument("--out", help="CrowdResult .npz to write (optional with --from-result and --usd)")
    p.add_argument("--planner", choices=("orca", "trace"), default="orca")
    p.add_argument("--motion", choices=("none", "kinematic", "physics"), default="none")
    p.add_argument("--policy", help="physics tracker weights (default assets/pace/tracker.pt)")
    p.add_argument("--clearance", type=float, default=PHYSICS_CLEARANCE,
                   help="physics: plan every agent's disc at least this wide (m; 0 = the scene's radii)")
    p.add_argument("--speed-cap", type=float, default=None,
                   help="physics: retime plans to at most this speed (m/s; default the tracker's training speed; 0 = no cap)")
    p.add_argument("--bodies", action="store_true", help="add rest skeletons and skinned bodies for baking")
    p.add_argument("--usd", help="also write the crowd as UsdSkel (.usd, .usda or .usdc)")
    p.add_argument("--instanced", action="store_true")
    p.add_argument("--fps", type=float, help="USD: resample the motion to this frame rate")
    p.add_argument("--frame-start", type=int, default=0, help="USD: the time code of the motion's first frame")
    p.add_argument("--plan-from", help="with --scene: animate this result's plans (kinematic) instead of planning")
    p.add_argument("--only", action="append", help="with --plan-from: re-plan (and animate) only these agents "
                   "(ids, comma separated, or the option repeated); the others keep their paths and motion from that result")
    p.add_argument("--seed", type=int, help="override the scene's seed")
    p.add_argument("--allow-outside-files", action="store_true",
                   help="let the scene use files outside its own folder (terrain meshes, heightfields)")
    add_trace_options(p)
    return p


def parse_ids(values: list[str], known: list[str]) -> list[str]:
    """Agent ids from --only values: each an id of `known` as it is (a name may hold a comma), else a comma
    separated list ("a,b , c"; empty items dropped)."""
    out = []
    for value in values:
        out += [value] if value in known else [part.strip() for part in value.split(",") if part.strip()]
    return out


def emit(**message) -> None:
    sys.stdout.write(json.dumps(message) + "\n")
    sys.stdout.flush()


def progress_lines(clock: Optional[Clock] = None):
    """The progress callback: one {"progress", "message"} line per report, with "eta" (seconds left) once
    the clock can tell."""
    clock = clock or Clock()

    def report(fraction: float, message: str) -> None:
        left = clock.remaining(fraction)
        emit(progress=round(fraction, 4), message=message, **({} if left is None else {"eta": round(left, 1)}))
    return report


def add_bodies(result) -> None:
    """Rest joints and skinned meshes of every agent's body shape, as the result's `bodies`."""
    from .motion.body import BodyShape, body_mesh, rest_joint_positions
    from .result import Bodies

    rest, verts = [], []
    faces = indices = weights = None
    for row in np.asarray(result.motion["body_shapes"]):
        shape = BodyShape.from_array(row)
        rest.append(rest_joint_positions(shape))
        v, f, ji, jw = body_mesh(shape)
        if faces is None:
            faces, indices, weights = f, ji, jw
        elif f.shape != faces.shape or not np.array_equal(f, faces):
            raise RuntimeError("body meshes of different shapes do not share one topology")
        verts.append(v)
    result.bodies = Bodies(rest_joints=rest, vertices=verts, faces=np.asarray(faces, dtype=np.int32),
                           joint_indices=np.asarray(indices, dtype=np.int32), joint_weights=weights)


def add_physics_summary(result) -> None:
    """For a physics result: the engine's summary lines (extra `physics_summary`) and the event kind names
    (`physics_event_kinds`, indexed by `physics_event_kind`), so a client shows them without the engine."""
    if "physics_fell" not in result.extras:
        return
    from .pace.follow import EVENT_KINDS, physics_summary
    result.extras["physics_summary"] = np.array(physics_summary(result.extras, result.agent_ids), dtype=np.str_)
    result.extras["physics_event_kinds"] = np.array(EVENT_KINDS, dtype=np.str_)


def check_outputs(args) -> None:
    """Refuse output paths that cannot work before any planning is done."""
    from .pipeline import check_usd_path
    from .result import OutputError

    for flag, value in (("--out", args.out), ("--usd", args.usd)):
        if value and Path(value).is_dir():
            raise OutputError(f"{flag} {value!r}: is a folder, not a file")
    if args.usd:
        check_usd_path(args.usd)


def run(args, progress: Progress) -> Path:
    from .result import CrowdResult, atomic_output
    from .scene import CrowdScene, check_seed

    check_outputs(args)
    if args.scene:
        # validate before loading any heavy stage
        scene = CrowdScene.from_json(args.scene, allow_outside_files=args.allow_outside_files)
        if args.seed is not None:
            scene.seed = check_seed(args.seed, "--seed")
        share = 0.9 if (args.usd or args.bodies) else 1.0
        if args.only:
            if not args.plan_from:
                raise ValueError("--only needs --plan-from: the earlier result whose other agents keep their paths")
            from .locked import replan
            result = replan(scene, CrowdResult.load(args.plan_from), parse_ids(args.only, scene.agent_ids), args.planner, args.motion,
                            progress.sub(0.0, share), planner_options(args) or None)
        elif args.plan_from:
            if args.motion != "kinematic":
                raise ValueError("--plan-from: only kinematic motion follows a finished plan (physics replans)")
            from .pipeline import animate
            plan = CrowdResult.load(args.plan_from)
            if plan.agent_ids != [a.id for a in scene.agents]:
                raise ValueError("--plan-from: the plan's agents are not the scene's")
            plan.motion, plan.bodies = {}, None  # the earlier motion's, not the one made here
            plan.extras = {k: v for k, v in plan.extras.items() if not k.startswith("physics_")}
            progress.report(0.0, "animating the current plan")
            result = animate(scene, plan, args.motion, progress.sub(0.0, share, f"{args.motion} motion: "),
                             policy=args.policy)
        else:
            from .pipeline import run_pipeline
            result = run_pipeline(scene, args.planner, args.motion, progress.sub(0.0, share),
                                  planner_options(args) or None, policy=args.policy, clearance=args.clearance,
                                  speed_cap=args.speed_cap)
    else:
        result = CrowdResult.load(args.from_result)
    if args.out is None and not (args.from_result and args.usd):
        raise ValueError("--out is needed (it may be left out only with --from-result and --usd)")
    if args.bodies:
        if not result.has_motion:
            raise ValueError("--bodies needs motion: run with --motion kinematic or physics")
        progress.report(0.92, "making bodies")
        add_bodies(result)
    add_physics_summary(result)
    # --out is renamed into place last, after the USD: a failure anywhere leaves both earlier files as they were
    with (atomic_output(args.out, "--out") if args.out else nullcontext()) as staged:
        if staged is not None:
            result.save(staged, atomic=False)
        if args.usd:
            progress.report(0.95, "writing USD")
            write_usd(result, args.usd, args.instanced, args.fps, args.frame_start)
    progress.report(1.0, "done")
    return Path(args.out) if args.out else Path(args.usd)


def write_usd(result, path, instanced: bool = False, fps: Optional[float] = None, frame_start: int = 0) -> None:
    """The crowd as UsdSkel, resampled to `fps` (default the motion's own) with frames from `frame_start`."""
    if not result.has_motion:
        raise ValueError("this result has no motion to write (it was only planned)")
    path = Path(path)
    if path.suffix not in (".usd", ".usda", ".usdc"):
        raise ValueError(f"USD path {str(path)!r} must end in .usd, .usda or .usdc")
    from .frames import resample
    from .usd_writer import write_crowd_usd
    motion = dict(result.motion)
    if fps is not None:
        root, quats = resample(np.asarray(motion["root_positions"], dtype=np.float64),
                               np.asarray(motion["joint_quaternions"], dtype=np.float64), float(motion["fps"]), fps)
        motion.update(fps=float(fps), root_positions=root, joint_quaternions=quats)
    from .result import atomic_output
    with atomic_output(path, "--usd") as tmp:  # a temporary file beside it (same suffix), renamed when complete
        write_crowd_usd(str(tmp), motion, result.agent_ids, instanced=instanced, frame_start=frame_start)


def _raise_cancelled(signum, frame):
    raise Cancelled("cancelled")


def main(argv: Optional[list[str]] = None) -> int:
    signal.signal(signal.SIGTERM, _raise_cancelled)
    signal.signal(signal.SIGINT, _raise_cancelled)
    try:
        args = build_parser().parse_args(argv)
    except _ArgumentError as e:
        emit(error=f"worker arguments: {e}")
        return EXIT_FAILED
    try:
        out = run(args, Progress(progress_lines()))
    except (Cancelled, KeyboardInterrupt):
        emit(cancelled=True)
        return EXIT_CANCELLED
    except ModuleNotFoundError as e:
        if (e.name or "").startswith(__package__):
            traceback.print_exc()
            emit(error=f"this engine build lacks the stage {e.name!r}")
            return EXIT_FAILED
        emit(error=f"the engine's Python lacks the module {e.name!r}: install the project's dependencies "
                   f"into {sys.executable}")
        return EXIT_FAILED
    except Exception as e:  # every failure becomes one clear line for the client; details go to stderr
        from .pipeline import PipelineError
        from .result import ResultError
        from .scene import SceneError
        if not isinstance(e, (SceneError, ResultError, PipelineError)):  # user input errors need no traceback
            traceback.print_exc()
        emit(error=str(e) or type(e).__name__)
        return EXIT_FAILED
    emit(result=str(out.resolve()))
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
