"""Small helpers for command output: ``--json`` prints exactly one JSON object on stdout."""

from __future__ import annotations

import json
import math
import sys
from typing import Any

from shared_schema.codec import to_json_object
from shared_schema.messages import ScanSummary


def _clean(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


def print_json(obj: Any) -> None:
    """Print ``obj`` as one JSON object on stdout (non-finite floats become null)."""
    sys.stdout.write(json.dumps(_clean(obj), allow_nan=False) + "\n")
    sys.stdout.flush()


def summary_json(summary: ScanSummary) -> dict[str, Any]:
    """The ``--json`` object of a scan summary (docs/record.md: the summary's fields; enums as strings)."""
    return to_json_object(summary)
