"""Real-time scheduling for the processes whose timing is the product: the control host and the rig.

``enable_realtime`` puts the calling thread under SCHED_FIFO before any other thread exists, so
every thread the process starts later (the control loop, the CAN, F/T and AHRS receivers,
Zenoh's own) inherits it, and optionally locks memory (no page faults in the loop). Where the
system does not allow it (not root, no CAP_SYS_NICE, a container), it logs why and the process
runs at normal priority — slower to react under load, never unsafe: the supervisor's
staleness checks still trip. Linux keeps 5 % of each second for normal processes
(``sched_rt_runtime_us``), so a runaway thread cannot lock the machine up.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os

log = logging.getLogger(__name__)

_MCL_CURRENT = 1
_MCL_FUTURE = 2


def enable_realtime(priority: int, lock_memory: bool = False) -> bool:
    """SCHED_FIFO at ``priority`` (1–99; 0 = leave as is) for this and future threads; True if granted."""
    if priority <= 0:
        return False
    if not hasattr(os, "sched_setscheduler"):
        log.warning("real-time scheduling is not available on this system")
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(min(99, priority)))
    except (PermissionError, OSError) as exc:
        log.warning("real-time scheduling refused (%s); running at normal priority", exc)
        return False
    if lock_memory:
        libc_name = ctypes.util.find_library("c")
        if libc_name is not None:
            libc = ctypes.CDLL(libc_name, use_errno=True)
            if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
                log.warning("mlockall refused (errno %d); memory stays pageable", ctypes.get_errno())
    log.info("SCHED_FIFO priority %d%s", priority, " with locked memory" if lock_memory else "")
    return True
