"""`python -m trace_pace_addon eval orca|trace|pacer|system`: command-line options -> the evaluators' typed
options. The repository's default paths (cache/, docs/results/) live here, not in the evaluators."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Optional

from ..clearance import PHYSICS_CLEARANCE
from ..progress import terminal_progress
from .report import write_report

REPO = Path(__file__).resolve().parents[2]
CACHE = REPO / "cache"
RESULTS = REPO / "docs" / "results"


def _command(target: str, argv: Optional[list[str]]) -> str:
    return f"python -m trace_pace_addon eval {target} " + " ".join(argv if argv is not None else sys.argv[1:])


def _items(text: str) -> tuple[str, ...]:
    return tuple(s.strip() for s in text.split(",") if s.strip())


def eval_orca(argv: Optional[list[str]] = None) -> int:
    from . import orca
    parser = argparse.ArgumentParser(prog="python -m trace_pace_addon eval orca",
                                     description=orca.__doc__.split("\n")[0])
    parser.add_argument("--orca-maps", default=str(CACHE / "orca_maps"), help="ORCA-Maps folder with scenes_test.npz")
    parser.add_argument("--eth-ucy-root", help="ETH/UCY data folder (default ../shared/data/eth_ucy)")
    parser.add_argument("--out", default=str(RESULTS / "orca_baseline.md"), help="markdown file to write")
    args = parser.parse_args(argv)
    options = orca.OrcaBaselineOptions(orca_maps=Path(args.orca_maps),
                                       eth_ucy_root=Path(args.eth_ucy_root) if args.eth_ucy_root else None)
    started = time.monotonic()
    eth_rows, maps = orca.evaluate(options, terminal_progress())
    command = "python -m trace_pace_addon eval orca" + "".join(f" {a}" for a in (argv if argv is not None else sys.argv[1:]))
    out = write_report(Path(args.out), orca.render(eth_rows, maps, command, time.monotonic() - started))
    print(f"wrote {out}")
    return 0


def trace_parser() -> argparse.ArgumentParser:
    from .trace_real import ETH_UCY
    p = argparse.ArgumentParser(prog="python -m trace_pace_addon eval trace",
                                description="Reproduce TRACE's Table 1 (ORCA-Maps) or a Table 2 analog (ETH/UCY).")
    p.add_argument("--table", choices=("orca", "real"), required=True)
    p.add_argument("--weights", help="TRACE weights (default: assets/trace/trace.pt)")
    p.add_argument("--mixed-weights", help="real: weights of a model trained on ORCA data and one split's ETH/UCY data")
    p.add_argument("--split-weights", default="assets/trace/eth_ucy/{split}/trace.pt",
                   help="real: per-split ETH/UCY weights, '{split}' replaced by the split name ('' for none)")
    p.add_argument("--cache", default=str(CACHE / "samples_orca_maps_test.npz"))
    p.add_argument("--orca-scenes", default=str(CACHE / "orca_maps" / "scenes_test.npz"))
    p.add_argument("--splits", default=",".join(ETH_UCY), help="real: comma-separated leave-one-out splits")
    p.add_argument("--models", help="real: only these models (comma-separated: ORCA-only,mixed,ETH/UCY)")
    p.add_argument("--cfg-weights", default="0,-0.5", help="real: classifier-free weights w to test (comma-separated)")
    p.add_argument("--guidance-splits", default="eth", help="real: splits of the guidance table ('' for none)")
    p.add_argument("--forecast-agents", type=int, default=1000, help="real: at most this many test samples per split")
    p.add_argument("--scenes", type=int, default=100, help="at most this many test scenes (per split)")
    p.add_argument("--max-agents", type=int, default=20, help="real: agents planned per scene")
    p.add_argument("--samples", type=int, default=20)
    p.add_argument("--steps", type=int, default=10, help="denoising steps (100 = faithful)")
    p.add_argument("--w", type=float, default=0.0, help="orca: classifier-free weight")
    p.add_argument("--guidance-grad", choices=("denoiser", "x0"), default="denoiser",
                   help="clean guidance gradient through the denoiser (reference) or on x0 only (fast)")
    p.add_argument("--guidance-weights", help="override guidance weights, 'name=value,...' (default: the released ones)")
    p.add_argument("--selection", choices=("scene", "joint"), default="scene",
                   help="with agent avoidance or groups: one sample index per scene (the reference) or a joint choice")
    p.add_argument("--rows", help="orca: only these guidance rows (comma-separated: none,obstacle,agent,waypoint,all)")
    p.add_argument("--methods", help="orca: only these methods (comma-separated: TRACE,TRACE-Filter,TRACE-Noisy)")
    p.add_argument("--no-orca", action="store_true", help="orca: skip the ORCA baseline row")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", help="markdown file (default docs/results/trace_<table>.md)")
    return p


def trace_options(args: argparse.Namespace):
    """The parsed `eval trace` flags as the table's options (Table1Options or Table2Options)."""
    from .trace import Table1Options
    from .trace_real import Table2Options
    common = dict(weights=args.weights, samples=args.samples, steps=args.steps, guidance_grad=args.guidance_grad,
                  guidance_weights=args.guidance_weights, selection=args.selection, scenes=args.scenes, seed=args.seed)
    if args.table == "orca":
        return Table1Options(**common, cache=Path(args.cache), orca_scenes=Path(args.orca_scenes), w=args.w,
                             rows=_items(args.rows) if args.rows else None,
                             methods=_items(args.methods) if args.methods else None, orca=not args.no_orca)
    return Table2Options(**common, cache_dir=CACHE, mixed_weights=args.mixed_weights,
                         split_weights=args.split_weights or None, splits=tuple(args.splits.split(",")),
                         models=_items(args.models) if args.models else None,
                         cfg_weights=tuple(float(w) for w in args.cfg_weights.split(",")),
                         guidance_splits=_items(args.guidance_splits), forecast_agents=args.forecast_agents,
                         max_agents=args.max_agents)


def eval_trace(argv: Optional[list[str]] = None) -> int:
    import torch

    from .trace import table_orca
    from .trace_real import table_real
    args = trace_parser().parse_args(argv)
    options = trace_options(args)
    torch.set_num_threads(args.threads)
    text = (table_orca if args.table == "orca" else table_real)(options, terminal_progress())
    out = write_report(Path(args.out or RESULTS / f"trace_{args.table}.md"),
                       text + f"\n\nCommand: `{_command('trace', argv)}`\n")
    print(f"wrote {out}")
    return 0


def eval_physics(argv: Optional[list[str]] = None, system: bool = False) -> int:
    """`eval pacer` (plans followed open loop) or, with `system`, `eval system` (the closed loop)."""
    from . import pacer
    from . import system as closed_loop
    name = "system" if system else "pacer"
    module = closed_loop if system else pacer
    p = argparse.ArgumentParser(prog=f"python -m trace_pace_addon eval {name}", description=module.__doc__.split("\n\n")[0])
    p.add_argument("--agents", type=int, default=30)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--scenes", type=int, default=2, help="scenes per setting")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--settings", default=",".join(pacer.SETTINGS))
    p.add_argument("--plans", default=",".join(closed_loop.SYSTEM_ROWS if system else pacer.PLANS))
    p.add_argument("--policy", default=None, help="tracker weights (default assets/pace/tracker.pt)")
    p.add_argument("--style", default=None, help="style judge (default assets/pace/style.pt)")
    p.add_argument("--radius", type=float, default=0.3, help="agents' disc radius in the scenes (m)")
    p.add_argument("--clearance", type=float, default=PHYSICS_CLEARANCE,
                   help=f"the planners see discs at least this wide (m, default {PHYSICS_CLEARANCE:g}; 0 = --radius)")
    p.add_argument("--speed-cap", type=float, default=None,
                   help="retime the plans to at most this speed (m/s; default: the tracker's training top speed; 0 = no cap)")
    p.add_argument("--out", default=None, help="write the table here (e.g. docs/results/pacer.md)")
    p.add_argument("--value", default=None, help="task value for the trace_value and trace_all_value rows (default assets/pace/value.pt)")
    args = p.parse_args(argv)
    kind = closed_loop.SystemEvalOptions if system else pacer.PacerEvalOptions
    options = kind(agents=args.agents, seconds=args.seconds, scenes=args.scenes, seed=args.seed,
                   settings=tuple(s for s in args.settings.split(",") if s),
                   plans=tuple(s for s in args.plans.split(",") if s), policy=args.policy, style=args.style, radius=args.radius, clearance=args.clearance,
                   speed_cap=args.speed_cap,
                   **({"value": Path(args.value) if args.value else None} if system else {}))
    try:
        options.check()
    except ValueError as e:
        p.error(str(e))
    command = (f"python -m trace_pace_addon eval {name} " + " ".join(argv if argv is not None else [])).strip()
    if system:
        from ..pace.value import DEFAULT_VALUE
        value = options.value or DEFAULT_VALUE
        if {"trace_value", "trace_all_value"} & set(options.plans) and not Path(value).is_file():
            p.error(f"--value: {value} not found (make it with `python -m trace_pace_addon train pace-value`)")
        text = closed_loop.system_table(closed_loop.run_system(options), options, command)
    else:
        text = pacer.table(pacer.run(options), options, command)
    print(text)
    if args.out:
        write_report(Path(args.out), text)
        print(f"wrote {args.out}")
    return 0


def main(target: str, argv: list[str]) -> int:
    """Dispatch `eval TARGET ...`; 2 with a usage line for an unknown target."""
    if target == "trace":
        return eval_trace(argv)
    if target in ("pacer", "system"):
        return eval_physics(argv, system=target == "system")
    if target == "orca":
        return eval_orca(argv)
    print("usage: python -m trace_pace_addon eval trace --table orca|real | orca | pacer | system", file=sys.stderr)
    return 2
