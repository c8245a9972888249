"""Run the benches: ``python -m bench [--full] [name …] [-- ARGS]``.

Every module of the ``bench`` package with a ``main()`` is a bench (``common`` is the shared
output). With no names all run in turn, fast ones first; each with short settings unless
``--full`` (then each module's own defaults, or longer runs where the defaults are short).
``-- ARGS`` passes ARGS to every named bench instead. A bench that fails is reported and the
others still run; the exit status is 1 if any failed. Each bench prints its table and writes
``bench/results/<name>.json``; ``docs/benchmarks.md`` says what each one measures.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import os
import pkgutil
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path

import bench

NOT_BENCHES = frozenset({"common", "__main__"})

ORDER = ("planner", "arcfit", "frame_clock", "imaging", "arc_normals", "ultrasound", "thickness", "sensors", "can",
         "rig", "control", "calibration", "system", "fuzz")
"""Run order: quick in-process benches first, the ones that start whole rigs last."""

SHORT_ARGS: dict[str, tuple[str, ...]] = {
    "arcfit": ("--quick",),
    "frame_clock": ("--frames", "1000", "--seeds", "2"),
    "imaging": ("--frames", "5", "--repeats", "1", "--trials", "2"),
    "arc_normals": ("--seeds", "0,1,2", "--trials", "2"),
    "ultrasound": ("--frames", "50", "--stream-s", "2"),
    "thickness": ("--subjects", "40", "--frames", "2"),
    "sensors": ("--seconds", "2"),
    "can": ("--samples", "200", "--seconds", "2"),
    "rig": ("--seconds", "4"),
    "control": ("--cycles", "300"),
    "calibration": ("--seeds", "1000,1001,1002"),
    "system": ("--pings", "300", "--frames", "100"),
    "fuzz": ("--per-key", "1000"),
}
"""Settings of the default (short) run, per bench; a bench not named runs with its defaults."""

FULL_ARGS: dict[str, tuple[str, ...]] = {
    "control": ("--cycles", "2000"),
    "system": ("--pings", "2000", "--frames", "500"),
}
"""``--full``: each bench's own defaults, except where those are already the short run."""


def available() -> list[str]:
    """The bench module names, in run order."""
    names = [mod.name for mod in pkgutil.iter_modules([str(Path(bench.__file__).parent)])
             if mod.name not in NOT_BENCHES and not mod.name.startswith("_")]
    rank = {name: i for i, name in enumerate(ORDER)}
    return sorted(names, key=lambda n: (rank.get(n, len(ORDER)), n))


def _call_main(main: Callable[..., object], prog: str, args: Sequence[str]) -> int:
    """Call a bench's ``main``: with ``args`` if it takes them, else with ``sys.argv`` set to them."""
    saved = sys.argv
    sys.argv = [prog, *args]  # for mains that parse sys.argv themselves
    try:
        result = main(list(args)) if inspect.signature(main).parameters else main()
    finally:
        sys.argv = saved
    return result if isinstance(result, int) else 0


def run_one(name: str, args: Sequence[str]) -> tuple[int, float]:
    """Import ``bench.<name>`` and run its ``main`` with ``args``; (exit status, seconds)."""
    t0 = time.monotonic()
    print(f"\n=== bench.{name} {' '.join(args)}".rstrip(), flush=True)
    try:
        module = importlib.import_module(f"bench.{name}")
        main = getattr(module, "main", None)
        if main is None:
            print(f"bench.{name} has no main(); skipped", file=sys.stderr)
            return 1, time.monotonic() - t0
        code = _call_main(main, f"python -m bench.{name}", args)
    except SystemExit as exc:  # argparse errors and mains that exit
        code = exc.code if isinstance(exc.code, int) else 1
    except Exception:  # one broken bench must not hide the others' numbers: say what broke, go on
        traceback.print_exc()
        code = 1
    return code, time.monotonic() - t0


def main(argv: Sequence[str] | None = None) -> int:
    """Run the named benches (all by default); returns 1 if any failed."""
    argv = list(sys.argv[1:] if argv is None else argv)
    passthrough: list[str] | None = None
    if "--" in argv:
        cut = argv.index("--")
        argv, passthrough = argv[:cut], argv[cut + 1:]
    names = available()
    parser = argparse.ArgumentParser(prog="python -m bench", description=__doc__.splitlines()[0])
    parser.add_argument("benches", nargs="*", metavar="name", help=f"any of: {', '.join(names)}")
    parser.add_argument("--full", action="store_true", help="longer runs (each bench's defaults or more)")
    parser.add_argument("--list", action="store_true", help="list the benches and exit")
    args = parser.parse_args(argv)
    if args.list:
        print("\n".join(names))
        return 0
    unknown = [n for n in args.benches if n not in names]
    if unknown:
        parser.error(f"unknown bench(es) {', '.join(unknown)}; available: {', '.join(names)}")
    chosen = args.benches or names
    os.environ.setdefault("RERUN_TELEMETRY", "0")
    outcome: list[tuple[str, int, float]] = []
    for name in chosen:
        if passthrough is not None:
            bench_args: tuple[str, ...] = tuple(passthrough)
        elif args.full:
            bench_args = FULL_ARGS.get(name, ())
        else:
            bench_args = SHORT_ARGS.get(name, ())
        code, seconds = run_one(name, bench_args)
        outcome.append((name, code, seconds))
    print(f"\n=== summary (load average {' '.join(f'{v:.1f}' for v in os.getloadavg())})")
    for name, code, seconds in outcome:
        print(f"  {name:<12} {'ok' if code == 0 else f'FAILED ({code})':<12} {seconds:7.1f} s")
    return 0 if all(code == 0 for _, code, _ in outcome) else 1


if __name__ == "__main__":
    raise SystemExit(main())
