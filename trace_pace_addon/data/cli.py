"""`python -m trace_pace_addon data {orca-maps,orca-interact,samples,stats} ...` (formats: docs/data_format.md)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Optional

from ..progress import Progress, terminal_progress


def _progress() -> Progress:
    return terminal_progress()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m trace_pace_addon data",
                                     description="Generate ORCA datasets, training-sample caches and normalisation stats.")
    sub = parser.add_subparsers(dest="what", required=True, metavar="WHAT")
    for kind in ("maps", "interact"):
        p = sub.add_parser(f"orca-{kind}", help=f"simulate ORCA-{kind.capitalize()} scenes")
        p.add_argument("--scenes", type=int, default=1000, help="number of scenes (split 80/10/10)")
        p.add_argument("--seed", type=int, default=0 if kind == "maps" else 1)
        p.add_argument("--out", required=True, help="output folder for scenes_{train,val,test}.npz")

    p = sub.add_parser("samples", help="extract agent-centric training samples into cache .npz files")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--source", help="an ORCA output folder (with scenes_<split>.npz)")
    src.add_argument("--eth-ucy", metavar="HELD_OUT", help="an ETH/UCY leave-one-out split: eth, hotel, univ, zara1, zara2")
    p.add_argument("--root", help="ETH/UCY data folder (default: ../shared/data/eth_ucy)")
    p.add_argument("--out", required=True, help="output prefix: writes PREFIX_{train,val,test}.npz")
    p.add_argument("--stride", type=int, default=None, help="frames between samples of one agent (default 5)")
    p.add_argument("--stats", action="store_true", help="also write normalisation stats of the train split")

    p = sub.add_parser("stats", help="normalisation statistics (add, div) of a sample cache's futures")
    p.add_argument("cache", help="a samples_*.npz file")
    p.add_argument("--out", help="stats .npz to write (default: stats_<cache name>.npz next to the cache)")
    return parser


def main(argv: Optional[list[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    if args.what.startswith("orca-"):
        from .orca_gen import generate
        for path in generate(args.what[5:], args.scenes, args.seed, args.out, _progress()):
            print(f"wrote {path}")
        return 0
    if args.what == "samples":
        from .samples import DEFAULT_STRIDE, extract_eth_ucy, extract_orca
        stride = args.stride or DEFAULT_STRIDE
        if args.source:
            paths = extract_orca(args.source, args.out, stride=stride, progress=_progress())
        else:
            paths = extract_eth_ucy(args.eth_ucy, args.out, root=args.root, stride=stride, progress=_progress())
        for path in paths:
            print(f"wrote {path}")
        if args.stats:
            from .stats import write_stats
            train = next(p for p in paths if p.name.endswith("_train.npz"))
            print(f"wrote {write_stats(train)}")
        return 0
    if args.what == "stats":
        from .stats import write_stats
        out = write_stats(Path(args.cache), args.out)
        print(f"wrote {out}")
        return 0
    return 2


if __name__ == "__main__":
    sys.exit(main())
