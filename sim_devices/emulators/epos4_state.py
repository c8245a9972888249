"""The CiA 402 power state machine of one simulated EPOS4, and its error log (0x603F, 0x1001, 0x1003).

:class:`PowerStateMachine` decodes controlwords into transitions (docs/protocols.md §3.3): fault
reset only on the rising edge of bit 7, no state command while bit 7 is high, quick stop and the
fault reaction ramping down before their end state. What a transition does to the motor is the
caller's, through the ``on_enable`` / ``on_power_off`` / ``on_fault_reset`` hooks. Callers hold
the drive's lock.
"""

from __future__ import annotations

from collections.abc import Callable

from shared_schema.devices.cia402 import (
    ERROR_HISTORY_LENGTH,
    Command,
    Controlword,
    DriveState,
    QuickStopOption,
    Statusword,
    decode_command,
    error_register_for,
)

POWERED: frozenset[DriveState] = frozenset({
    DriveState.READY_TO_SWITCH_ON, DriveState.SWITCHED_ON, DriveState.OPERATION_ENABLED,
    DriveState.QUICK_STOP_ACTIVE, DriveState.FAULT_REACTION_ACTIVE,
})
"""States in which the drive reports voltage enabled (statusword bit 4)."""
RAMPING: frozenset[DriveState] = frozenset({DriveState.QUICK_STOP_ACTIVE, DriveState.FAULT_REACTION_ACTIVE})
"""States in which the drive brakes on the quick-stop ramp (0x6085)."""
AT_REST: frozenset[DriveState] = frozenset({
    DriveState.SWITCHED_ON, DriveState.READY_TO_SWITCH_ON, DriveState.SWITCH_ON_DISABLED,
})
"""Power stage off, no fault: the drive reports its (absent) target as reached."""

_FROM: dict[Command, frozenset[DriveState]] = {
    Command.QUICK_STOP: frozenset({DriveState.OPERATION_ENABLED, DriveState.READY_TO_SWITCH_ON,
                                   DriveState.SWITCHED_ON}),
    Command.SHUTDOWN: frozenset({DriveState.SWITCH_ON_DISABLED, DriveState.SWITCHED_ON,
                                 DriveState.OPERATION_ENABLED}),
    Command.SWITCH_ON: frozenset({DriveState.READY_TO_SWITCH_ON, DriveState.OPERATION_ENABLED}),
    Command.ENABLE_OPERATION: frozenset({DriveState.READY_TO_SWITCH_ON, DriveState.SWITCHED_ON,
                                         DriveState.QUICK_STOP_ACTIVE}),
}
"""The states each command leaves (disable voltage leaves every state but the fault ones)."""


def state_bits(state: DriveState) -> int:
    """Statusword bits 0–6 the drive reports in ``state``: the state's own bits, plus voltage
    enabled (bit 4) while the power stage has voltage."""
    return state.bits | (Statusword.VOLTAGE_ENABLED if state in POWERED else 0)


class PowerStateMachine:
    """CiA 402 states and the controlword decoding of one drive."""

    def __init__(self, on_enable: Callable[[], None], on_power_off: Callable[[], None],
                 on_fault_reset: Callable[[], None]) -> None:
        self.state = DriveState.SWITCH_ON_DISABLED
        self.controlword = 0
        self._on_enable = on_enable
        self._on_power_off = on_power_off
        self._on_fault_reset = on_fault_reset

    @property
    def halt(self) -> bool:
        """Controlword bit 8 (halt) of the last controlword."""
        return bool(self.controlword & Controlword.HALT)

    def controlword_written(self, controlword: int) -> int | None:
        """Take a new controlword; returns the previous one if a state command was taken (so the
        caller can look for mode-specific edges), None if it was not (fault states, bit 7 high)."""
        previous, self.controlword = self.controlword, controlword
        if self.state == DriveState.FAULT:
            if controlword & ~previous & Controlword.FAULT_RESET:
                self.state = DriveState.SWITCH_ON_DISABLED
                self._on_fault_reset()
            return None
        if self.state == DriveState.FAULT_REACTION_ACTIVE or controlword & Controlword.FAULT_RESET:
            return None  # bit 7 high: no state command is taken (CiA 402)
        command = decode_command(controlword)
        if command == Command.DISABLE_VOLTAGE:
            self.power_off(DriveState.SWITCH_ON_DISABLED)
        elif command is not None and self.state in _FROM[command]:
            self._apply(command)
        return previous

    def _apply(self, command: Command) -> None:
        if command == Command.QUICK_STOP:
            if self.state == DriveState.OPERATION_ENABLED:
                self.state = DriveState.QUICK_STOP_ACTIVE  # the motor keeps its speed and ramps down
            else:
                self.power_off(DriveState.SWITCH_ON_DISABLED)
        elif command == Command.SHUTDOWN:
            self.power_off(DriveState.READY_TO_SWITCH_ON)
        elif command == Command.SWITCH_ON:
            self.power_off(DriveState.SWITCHED_ON)
        else:
            self.state = DriveState.OPERATION_ENABLED
            self._on_enable()

    def power_off(self, state: DriveState) -> None:
        """Go to ``state`` with the power stage off."""
        self.state = state
        self._on_power_off()

    def fault(self) -> bool:
        """Enter the fault reaction (if moving) or FAULT; False if already faulted."""
        if self.state in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE):
            return False
        moving = self.state in (DriveState.OPERATION_ENABLED, DriveState.QUICK_STOP_ACTIVE)
        self.state = DriveState.FAULT_REACTION_ACTIVE if moving else DriveState.FAULT
        return True

    def ramp_ended(self, quick_stop_option: int) -> None:
        """The quick-stop ramp reached standstill: FAULT after a fault reaction; after a quick stop,
        SWITCH ON DISABLED or stay, as 0x605A says."""
        if self.state == DriveState.FAULT_REACTION_ACTIVE:
            self.state = DriveState.FAULT
        elif self.state == DriveState.QUICK_STOP_ACTIVE and quick_stop_option == QuickStopOption.RAMP_THEN_DISABLED:
            self.power_off(DriveState.SWITCH_ON_DISABLED)


class ErrorLog:
    """0x603F (error code), 0x1001 (error register) and 0x1003 (history, newest first)."""

    def __init__(self) -> None:
        self.code = 0
        self.register = 0
        self.history: list[int] = []

    def record(self, code: int) -> int:
        """Log EMCY ``code``; returns its error register."""
        self.code = code
        self.register = error_register_for(code)
        self.history.insert(0, code)
        del self.history[ERROR_HISTORY_LENGTH:]
        return self.register

    def reset(self) -> None:
        """A fault reset: no current error (the history stays)."""
        self.code = 0
        self.register = 0

    def history_entry(self, subindex: int) -> int:
        """0x1003 sub ``subindex``: the count at 0, else that entry (0 past the end)."""
        if subindex == 0:
            return len(self.history)
        return self.history[subindex - 1] if subindex <= len(self.history) else 0
