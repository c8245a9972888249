"""Reading JSON-lines files while they are written: the record's ``*.jsonl`` and the rig's truth log.

Their writers append one JSON object a line and flush; a reader that runs meanwhile (a test, a bench,
a tool following a scan) can meet a last line that is only half there, and a crash can leave one
behind. Such a line is not data yet, so it is skipped, not an error.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def read_jsonl(path: str | Path) -> list[dict[str, Any]]:
    """Every complete JSON line of the file at ``path``, in order (a line that is not JSON is skipped)."""
    rows = []
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                continue  # a line still being written, or the half-line a crash left
    return rows
