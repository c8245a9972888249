"""Shared bench output: a table on stdout and JSON under ``bench/results/``."""

from __future__ import annotations

import json
import platform
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def report(name: str, columns: Sequence[str], rows: Sequence[Sequence[Any]],
           extra: Mapping[str, Any] | None = None) -> Path:
    """Print ``rows`` as a table and write ``bench/results/<name>.json``; returns the JSON path."""
    widths = [max(len(str(c)), *(len(_fmt(r[i])) for r in rows)) if rows else len(str(c))
              for i, c in enumerate(columns)]
    print(" | ".join(str(c).ljust(w) for c, w in zip(columns, widths, strict=True)))
    print("-+-".join("-" * w for w in widths))
    for r in rows:
        print(" | ".join(_fmt(v).ljust(w) for v, w in zip(r, widths, strict=True)))
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    path = RESULTS_DIR / f"{name}.json"
    doc = {
        "bench": name,
        "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {"python": platform.python_version(), "node": platform.node(), "cpu": platform.processor()},
        "columns": list(columns),
        "rows": [list(r) for r in rows],
        **(extra or {}),
    }
    path.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    return path


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)
