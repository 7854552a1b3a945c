"""``egoflow-warp data <command>``: ``synth`` (generate the synthetic benchmark) and ``stats`` (summarise one).

Examples::

    egoflow-warp data synth --out data/kitchens --rooms 100 --episodes-per-room 100 --seed 0
    egoflow-warp data stats data/kitchens            # prints tables, writes data/kitchens/stats.png
"""

from __future__ import annotations

import argparse
import os
import sys
import time

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="egoflow-warp data", description="synthetic kitchen benchmark and dataset tools")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("synth", help="generate procedural kitchens and certified collision-free episodes")
    s.add_argument("--out", required=True, help="output directory (created)")
    s.add_argument("--rooms", type=int, required=True, help="number of rooms")
    s.add_argument("--episodes-per-room", type=int, required=True, help="episodes per room")
    s.add_argument("--seed", type=int, default=0, help="random seed (same seed -> byte-identical files)")
    s.add_argument("--workers", type=int, default=None, help="processes (default: number of CPU cores)")
    s.add_argument("--frames", type=int, default=80, help="frames per trajectory (default 80)")
    s.add_argument("--fps", type=float, default=20.0, help="frames per second (default 20)")
    s.add_argument("--history", type=int, default=None, help="observed frames (default round(0.3 * frames))")
    s.add_argument("--no-egocentric", action="store_true", help="keep all surface samples instead of the visible ones")
    s.add_argument("--splits", default="train=0.7,val=0.1,test=0.1,ood=0.1", help="room fractions per split")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    t = sub.add_parser("stats", help="print dataset statistics and write a figure")
    t.add_argument("path", help="dataset directory")
    t.add_argument("--figure", default=None, help="figure path (default DIR/stats.png)")
    t.add_argument("--rooms-in-figure", type=int, default=4, help="rooms drawn top-down (default 4)")
    t.add_argument("--no-figure", action="store_true", help="print only")
    return p


def _parse_splits(text: str) -> dict[str, float]:
    out = {}
    for item in text.split(","):
        name, _, value = item.partition("=")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise SystemExit(f"--splits: expected name=fraction,..., got {text!r}") from None
    return out


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(sys.argv[1:] if argv is None else argv)
    if args.command == "synth":
        from .synthetic import synthesize

        start = time.perf_counter()
        try:
            manifest = synthesize(args.out, rooms=args.rooms, episodes_per_room=args.episodes_per_room, seed=args.seed,
                                  workers=args.workers, splits=_parse_splits(args.splits), num_frames=args.frames,
                                  fps=args.fps, history=args.history, egocentric=not args.no_egocentric,
                                  progress=not args.no_progress)
        except ValueError as exc:
            print(f"egoflow-warp data synth: {exc}", file=sys.stderr)
            return 2
        took = time.perf_counter() - start
        total = sum(manifest["counts"].values())
        print(f"wrote {total} episodes in {len(manifest['scenes'])} rooms to {args.out} in {took:.1f} s "
              f"({args.workers or os.cpu_count()} workers); per split: {manifest['counts']}")
        return 0
    from .stats import dataset_stats, format_stats, write_figure

    try:
        stats = dataset_stats(args.path)
    except ValueError as exc:
        print(f"egoflow-warp data stats: {exc}", file=sys.stderr)
        return 2
    print(format_stats(stats))
    if not args.no_figure:
        fig_path = args.figure or os.path.join(args.path, "stats.png")
        write_figure(args.path, stats, fig_path, rooms=args.rooms_in_figure)
        print(f"figure: {fig_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
