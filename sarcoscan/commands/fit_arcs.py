"""``sarcoscan fit-arcs POINTS.csv [--arcs N|auto] [--method fast|paper] [--json]`` (docs/cli.md).

POINTS.csv: header ``x,y`` or ``x,y,arc`` (integer arc label per row: the paper's manual
clustering), then one point per row in mm, in order along the surface. Default: the labels if
given, else one arc. ``--arcs`` with a labelled file must repeat the number of labels (anything
else is a conflict, exit 2): silently overriding the labels would hide which clustering ran.
Row indices in the output (``first_index``/``last_index``) count data rows from 0, the first
row after the header; blank lines are skipped and not counted.
"""

from __future__ import annotations

import argparse
import csv
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt

from imaging_host.arcfit import ArcFitResult, ArcJoin, FitMethod, fit_arcs, parse_arc_count
from sarcoscan.output import print_json
from shared_schema.errors import InputError
from shared_schema.parsing import NumberError, finite_float

HEADER_POINTS = ("x", "y")
HEADER_LABELLED = ("x", "y", "arc")


@dataclass(frozen=True)
class PointsFile:
    """The rows of a points CSV: points (n, 2) in mm and, if given, one integer label per row."""

    points_mm: npt.NDArray[np.float64]
    labels: npt.NDArray[np.int64] | None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The fit-arcs arguments."""
    parser.add_argument("points", type=Path, metavar="POINTS.csv",
                        help="CSV with header x,y or x,y,arc (mm, rows in order along the surface)")
    parser.add_argument("--arcs", type=_arcs_arg, default=None, metavar="N|auto",
                        help="number of contiguous arcs, or 'auto' (default: the file's labels, else 1)")
    parser.add_argument("--method", choices=[m.value for m in FitMethod], default=FitMethod.FAST.value,
                        help="fast: algebraic fit + least squares; paper: Algorithms A1-A3 (default: fast)")
    parser.add_argument("--join", choices=[j.value for j in ArcJoin], default=ArcJoin.NONE.value,
                        help="none: each arc fitted on its own (the paper); tangent: several arcs refitted as one "
                             "tangent-continuous chain, as the scans' fits are (default: none)")
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def _arcs_arg(text: str) -> int | Literal["auto"]:
    try:
        return parse_arc_count(text)
    except InputError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def read_points_csv(path: Path) -> PointsFile:
    """Read a points CSV (header ``x,y`` or ``x,y,arc``); InputError naming the bad line."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read: {exc}") from exc
    rows = list(csv.reader(text.splitlines()))
    if not rows or not any(cell.strip() for cell in rows[0]):
        raise InputError(f"{path}: empty file; expected a header x,y or x,y,arc")
    header = tuple(cell.strip().lower() for cell in rows[0])
    if header not in (HEADER_POINTS, HEADER_LABELLED):
        raise InputError(f"{path}: line 1: header must be 'x,y' or 'x,y,arc', got {','.join(rows[0])!r}")
    labelled = header == HEADER_LABELLED
    points: list[tuple[float, float]] = []
    labels: list[int] = []
    for line_no, row in enumerate(rows[1:], start=2):
        if not any(cell.strip() for cell in row):
            continue  # blank lines (a trailing newline) carry no point
        if len(row) != len(header):
            raise InputError(f"{path}: line {line_no}: expected {len(header)} values, got {len(row)}")
        x, y = (_number(path, line_no, name, cell) for name, cell in zip(HEADER_POINTS, row, strict=False))
        points.append((x, y))
        if labelled:
            labels.append(_label(path, line_no, row[2]))
    if not points:
        raise InputError(f"{path}: no points after the header")
    return PointsFile(np.array(points, dtype=np.float64),
                      np.array(labels, dtype=np.int64) if labelled else None)


def _number(path: Path, line_no: int, name: str, cell: str) -> float:
    try:
        return finite_float(cell)
    except NumberError as exc:
        problem = "not finite" if exc.is_number else "not a number"
        raise InputError(f"{path}: line {line_no}: {name} is {problem}: {cell.strip()!r}") from None


def _label(path: Path, line_no: int, cell: str) -> int:
    try:
        return int(cell.strip())
    except ValueError:
        raise InputError(f"{path}: line {line_no}: arc label must be an integer, got {cell.strip()!r}") from None


def format_table(result: ArcFitResult, n_points: int) -> str:
    """A readable table of the fitted arcs (mm, degrees) and Eq. 1 / Eq. 2."""
    joined = ", joined tangentially" if result.joined else ""
    lines = [f"{len(result.arcs)} arc(s) fitted to {n_points} points, method {result.method}{joined}",
             f"{'arc':>3}  {'centre x':>9}  {'centre y':>9}  {'radius':>8}  {'points':>6}  {'rows':>7}  "
             f"{'from':>8}  {'to':>8}",
             f"{'':>3}  {'mm':>9}  {'mm':>9}  {'mm':>8}  {'':>6}  {'':>7}  {'deg':>8}  {'deg':>8}"]
    for k, a in enumerate(result.arcs, start=1):
        rows = f"{a.first_index}-{a.last_index}"
        lines.append(f"{k:>3}  {a.center_x_mm:9.2f}  {a.center_y_mm:9.2f}  {a.radius_mm:8.2f}  {a.n_points:6d}  "
                     f"{rows:>7}  {a.from_deg:8.2f}  {a.to_deg:8.2f}")
    lines.append(f"total error (Eq. 1) {result.total_error_mm:.3f} mm, "
                 f"average error (Eq. 2) {result.average_error_mm:.3f} mm")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Fit the arcs and print them (table, or one JSON object with --json)."""
    data = read_points_csv(args.points)
    result = fit_arcs(data.points_mm, labels=data.labels, arcs=args.arcs, method=args.method, join=args.join)
    if args.json:
        print_json(result.to_json())
    else:
        print(format_table(result, len(data.points_mm)))
    return 0
