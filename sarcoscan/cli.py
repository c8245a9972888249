"""The ``sarcoscan`` console script: argument parsing and dispatch, nothing else.

Each subcommand lives in ``sarcoscan/commands/<name>.py`` with ``add_arguments(parser)`` and
``run(args) -> int``; it is imported only when used, so ``fit-arcs`` does not load Zenoh.
Errors: any :class:`SarcoscanError` (and bad arguments) → exit 2 and one line on stderr.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence
from typing import NoReturn

from sarcoscan import __version__
from shared_schema.errors import SarcoscanError

# name → (module under sarcoscan.commands, one-line help). Order = order in --help.
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("demo", "run the loopback demo: rig, both hosts and viewer bridge, one scan"),
    "fit-arcs": ("fit_arcs", "fit circular arcs to surface points (CSV)"),
    "plan": ("plan", "plan the probe poses along fitted arcs"),
    "rig": ("rig", "run the simulated rig (every device on its wire protocol)"),
    "rig-fault": ("rig_fault", "inject a fault into a running simulated rig"),
    "imaging-host": ("imaging_host", "run the imaging host (camera, arcs, ultrasound, thickness)"),
    "control-host": ("control_host", "run the control host (drives, force loop, safety)"),
    "scan": ("scan", "ask the running hosts for a scan"),
    "stiffness": ("stiffness", "measure the thigh stiffness (paper §3.1, Eq. 20)"),
    "estop": ("estop", "emergency stop: quick-stop the rig (--reset: clear the latch)"),
    "calibrate": ("calibrate", "run a calibration routine on the rig (stored in the control host's calibration file)"),
    "release": ("release", "after a quick stop in contact: raise r slowly, force-watched"),
    "doctor": ("doctor", "check that every configured device answers"),
    "viewer": ("viewer", "bridge sarco/** to a Rerun viewer or file"),
    "report": ("report", "write the HTML report of a scan record"),
    "replay": ("replay", "publish a recorded scan again (under <rig>-replay)"),
    "thickness": ("thickness", "measure the muscle thickness in saved images (PNG, TIFF, DICOM) or a record"),
}


class _Parser(argparse.ArgumentParser):
    """argparse that reports a usage error as one line and exit status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def _chosen_command(argv: Sequence[str]) -> str | None:
    """The subcommand named in ``argv`` (the first word that is one), without importing anything."""
    return next((a for a in argv if a in COMMANDS), None)


def build_parser(argv: Sequence[str] = ()) -> argparse.ArgumentParser:
    """The parser; only the chosen subcommand's module is imported (so ``fit-arcs`` starts fast)."""
    levels = ["debug", "info", "warning", "error"]
    parser = _Parser(prog="sarcoscan", description=__doc__.splitlines()[0])
    parser.add_argument("--log-level", default="warning", choices=levels, help="logging verbosity (stderr)")
    # the same option after the subcommand; SUPPRESS so it does not reset a value given before it
    common = _Parser(add_help=False)
    common.add_argument("--log-level", default=argparse.SUPPRESS, choices=levels, help="logging verbosity (stderr)")
    parser.add_argument("--version", action="version", version=f"sarcoscan {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    chosen = _chosen_command(argv)
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text, parents=[common])
        p.add_argument("--version", action="version", version=f"sarcoscan {__version__}")
        if name != chosen:
            continue
        try:
            mod = importlib.import_module(f"sarcoscan.commands.{module}")
        except ModuleNotFoundError as exc:
            if exc.name != f"sarcoscan.commands.{module}":
                raise
            p.set_defaults(_missing=name)
            continue
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level.upper()), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    if getattr(args, "_missing", None):
        print(f"sarcoscan {args.command}: not available in this build", file=sys.stderr)
        return 2
    try:
        return int(args._run(args))
    except SarcoscanError as exc:
        print(f"sarcoscan {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"sarcoscan {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # never a traceback for the user; --log-level debug shows it
        logging.getLogger("sarcoscan").debug("internal error", exc_info=True)
        print(f"sarcoscan {args.command}: internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
