"""``sarcoscan plan ARCS.json``: plan the probe poses of a θ sweep along fitted arcs (docs/cli.md)."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from control_host.planner import Plan, PlanMethod, plan_sweep
from sarcoscan.output import print_json
from shared_schema.errors import ConfigError, InputError, SchemaError
from shared_schema.messages import Arc
from shared_schema.robot import load_robot

DEFAULT_THETA = "45:127"
"""The paper's sweep (§3.2), degrees."""
DEFAULT_DTHETA_DEG = 0.5
MAX_DTHETA_DEG = 5.0
"""Coarser steps than this leave the arc between poses; the loop interpolates between them."""

_ARC_NUMBERS = ("center_x_mm", "center_y_mm", "radius_mm")
_ARC_ANGLES = ("from_deg", "to_deg")
_ARC_COUNTS = ("n_points", "first_index", "last_index")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``sarcoscan plan``."""
    parser.add_argument("arcs", metavar="ARCS.json", help="the output of `sarcoscan fit-arcs --json`")
    parser.add_argument("--theta", default=DEFAULT_THETA, metavar="A:B",
                        help=f"joint θ range in degrees, both ends included (default {DEFAULT_THETA})")
    parser.add_argument("--dtheta", type=float, default=DEFAULT_DTHETA_DEG, metavar="D",
                        help=f"θ step in degrees, 0 < D ≤ {MAX_DTHETA_DEG:g} (default {DEFAULT_DTHETA_DEG:g})")
    parser.add_argument("--method", choices=[m.value for m in PlanMethod], default=PlanMethod.EXACT.value,
                        help="exact closed form (default) or the paper's Jacobian stepping (Eq. 6–19)")
    parser.add_argument("--probe-offset", type=float, default=None, metavar="H",
                        help="H, ψ centre to contact point, mm (default: the robot description)")
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def parse_theta_range(text: str) -> tuple[float, float]:
    """``"A:B"`` → (A, B) in degrees; raises ``ConfigError`` when malformed or not finite."""
    parts = text.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        a, b = float(parts[0]), float(parts[1])
    except ValueError:
        raise ConfigError(f"--theta must be A:B in degrees (e.g. {DEFAULT_THETA}), got {text!r}") from None
    if not (math.isfinite(a) and math.isfinite(b)):
        raise ConfigError(f"--theta must be finite degrees, got {text!r}")
    return a, b


def _number(obj: dict[str, Any], key: str, where: str) -> float:
    value = obj.get(key)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise InputError(f"{where}: {key} must be a finite number, got {value!r}")
    return float(value)


def arcs_from_document(doc: Any, source: str) -> list[Arc]:
    """The arcs of a fit-arcs JSON document (``{"arcs": [...]}``); a single arc may omit
    ``from_deg``/``to_deg`` and the point counts. Raises ``InputError`` naming what is wrong."""
    if not isinstance(doc, dict) or not isinstance(doc.get("arcs"), list) or not doc["arcs"]:
        raise InputError(f"{source}: expected the fit-arcs JSON object with a non-empty \"arcs\" list")
    items = doc["arcs"]
    arcs = []
    for i, item in enumerate(items):
        where = f"{source}: arcs[{i}]"
        if not isinstance(item, dict):
            raise InputError(f"{where} is not an object")
        values = {k: _number(item, k, where) for k in _ARC_NUMBERS}
        for k in _ARC_ANGLES:
            # one arc needs no hand-over, so its end angles may be absent
            values[k] = _number(item, k, where) if (len(items) > 1 or k in item) else 0.0
        counts = {k: int(_number(item, k, where)) if k in item else 0 for k in _ARC_COUNTS}
        try:
            arcs.append(Arc(**values, **counts))  # type: ignore[arg-type]
        except SchemaError as exc:
            raise InputError(f"{where}: {exc}") from exc
    return arcs


def load_arcs(path: str) -> list[Arc]:
    """Read ARCS.json (the fit-arcs output) → arcs; ``InputError`` when unreadable or malformed."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read {path}: {getattr(exc, 'strerror', None) or exc}") from exc
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from exc
    return arcs_from_document(doc, path)


def _print_table(plan: Plan) -> None:
    print(f"method {plan.method}, H = {plan.probe_offset_mm:g} mm, {len(plan.poses)} poses")
    print(f"{'theta_deg':>9} {'r_mm':>8} {'psi_deg':>8} {'arc':>3} {'x_mm':>8} {'y_mm':>8} {'phi_deg':>8}")
    for p in plan.poses:
        print(f"{p.theta_deg:9.2f} {p.r_mm:8.3f} {p.psi_deg:8.3f} {p.arc:3d} "
              f"{p.x_mm:8.3f} {p.y_mm:8.3f} {p.phi_deg:8.3f}")


def run(args: argparse.Namespace) -> int:
    """Plan the sweep and print it (a table, or one JSON object with ``--json``)."""
    theta_from, theta_to = parse_theta_range(args.theta)
    dtheta = float(args.dtheta)
    if not (math.isfinite(dtheta) and 0.0 < dtheta <= MAX_DTHETA_DEG):
        raise ConfigError(f"--dtheta must be in (0, {MAX_DTHETA_DEG:g}] degrees, got {args.dtheta}")
    robot = load_robot()
    if args.probe_offset is not None:
        robot = robot.with_probe_offset(float(args.probe_offset))
    arcs = load_arcs(args.arcs)
    plan = plan_sweep(arcs, theta_from, theta_to, dtheta, method=args.method, robot=robot)
    if args.json:
        print_json(plan.to_json())
    else:
        _print_table(plan)
    return 0
