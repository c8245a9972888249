"""The two-machine system across two network namespaces, TLS with mutual authentication on."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.system.conftest import RIG_ID, LabSystem

pytestmark = [pytest.mark.system, pytest.mark.timeout(900)]


def _summary(proc_stdout: str) -> dict[str, object]:
    value = json.loads(proc_stdout)
    assert isinstance(value, dict)
    return value


def _maps_dev_shm(pid: int) -> bool:
    return "/dev/shm/" in Path(f"/proc/{pid}/maps").read_text(encoding="utf-8", errors="replace")


def test_full_scan_across_the_link(lab_system: LabSystem) -> None:
    proc = lab_system.scan()
    assert proc.returncode == 0, f"{proc.stderr[-3000:]}\n{lab_system.host_failure()}"
    summary = _summary(proc.stdout)
    assert summary["status"] == "complete"
    # the hosts talked over TLS only, never through shared memory
    for name, host in lab_system.hosts.items():
        assert not _maps_dev_shm(host.pid), f"the {name} host maps /dev/shm"
