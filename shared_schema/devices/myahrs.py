"""myAHRS+ (Withrobot): the ASCII serial framing and its vocabulary, written once.

The production driver (``control_host.drivers.myahrs``) and the emulator
(``sim_devices.emulators.myahrs``) both frame and split their lines with these functions; the
contract tests check them against frames quoted from the vendor's user guide and SDK
(docs/protocols.md §2).

A frame is ``<start><body>*CC\\r\\n``: start ``@`` for a request (host → sensor), ``~`` for a
response, ``$`` for a data sentence; fields separated by ``,``. ``CC`` is the 8-bit XOR of every
byte from the start character (included, unlike NMEA) up to the ``*``, as two uppercase hex
digits (docs/protocols.md §2.2). A response's first field is the request's command with ``@``
turned into ``~``, its second ``OK`` or ``ERROR``, the rest ``name=value`` attributes (§2.3).
"""

from __future__ import annotations

import enum
from collections.abc import Iterable, Sequence
from typing import Final

DEFAULT_BAUDRATE: Final = 115200
"""The SDK's and the ROS driver's baud rate (8N1, raw)."""
SUPPORTED_BAUDRATES: Final = (9600, 14400, 19200, 38400, 57600, 115200, 230400, 460800)
"""What ``@baudrate`` accepts."""
MAX_RATE_HZ: Final = 100
"""The output rate at divider 1 (Hz); the sensor reports it as ``max_rate`` in ``~divider``."""
MAX_DIVIDER: Final = 255
"""The largest ``@divider`` (output rate = max_rate / divider)."""

REQUEST_START: Final = "@"
RESPONSE_START: Final = "~"
DATA_START: Final = "$"
CHECKSUM_SEPARATOR: Final = "*"
FIELD_SEPARATOR: Final = ","
ATTRIBUTE_SEPARATOR: Final = "="
FRAME_END: Final = "\r\n"
OK: Final = "OK"
ERROR: Final = "ERROR"


class Command(enum.StrEnum):
    """Requests the sensor answers (``@<command>[,args]``)."""

    PING = "ping"
    VERSION = "version"
    SN = "sn"
    ID = "id"
    SENSITIVITY = "sensitivity"
    MODE = "mode"
    ASC_OUT = "asc_out"
    BIN_OUT = "bin_out"
    DIVIDER = "divider"
    TRIG = "trig"              # no response: one data sentence (trigger mode only)
    BAUDRATE = "baudrate"
    SET_OFFSET = "set_offset"
    CLR_OFFSET = "clr_offset"
    CALIB = "calib"
    SAVE = "save"
    FACTORY = "factory"
    STAT = "stat"


class Attribute(enum.StrEnum):
    """``name=value`` attribute names of the responses the driver reads (``~divider``)."""

    DIVIDER = "divider"
    MAX_RATE = "max_rate"


class ModeLetter(enum.StrEnum):
    """The letters of ``@mode``: output A(SCII) or B(inary), C(ontinuous) or T(rigger) — ``AC``, ``AT``, ``BC``."""

    ASCII = "A"
    BINARY = "B"
    CONTINUOUS = "C"
    TRIGGER = "T"


class AsciiFormat(enum.StrEnum):
    """``@asc_out`` formats; the data sentence is ``$<format>,seq,…``."""

    RIIMU = "RIIMU"
    IMU = "IMU"
    RPY = "RPY"
    QUAT = "QUAT"
    RPYIMU = "RPYIMU"
    QUATIMU = "QUATIMU"

    @property
    def sentence(self) -> str:
        """The first field of its data sentence, e.g. ``$RPY``."""
        return f"{DATA_START}{self.value}"


ATTITUDE_FORMATS: Final = (AsciiFormat.RPY, AsciiFormat.RPYIMU)
"""Sentences whose fields 2–4 are roll, pitch, yaw (deg) after the sequence number."""


class BinaryItem(enum.StrEnum):
    """``@bin_out`` items."""

    EULER = "EULER"
    QUATERNION = "QUATERNION"
    IMU = "IMU"
    RIIMU = "RIIMU"


class CalibSensor(enum.StrEnum):
    """``@calib`` sensor types."""

    ACCEL = "A"
    GYRO = "G"
    MAG = "M"


def checksum(data: bytes | str) -> int:
    """The XOR of every byte of ``data`` (a frame's body, start character included)."""
    raw = data.encode("latin-1") if isinstance(data, str) else data
    value = 0
    for byte in raw:
        value ^= byte
    return value


def frame(body: str, checksum_value: int | None = None) -> bytes:
    """``body*CC\\r\\n`` as bytes; ``body`` starts with ``@``, ``~`` or ``$``.

    ``checksum_value`` overrides the checksum (to emulate line noise); None computes it.
    """
    value = checksum(body) if checksum_value is None else checksum_value
    return f"{body}{CHECKSUM_SEPARATOR}{value:02X}{FRAME_END}".encode("ascii")


def request(command: str, *args: str) -> bytes:
    """``@command[,arg…]*CC\\r\\n``."""
    return frame(FIELD_SEPARATOR.join([f"{REQUEST_START}{command}", *args]))


def response(command: str, attributes: Iterable[str] = (), ok: bool = True) -> bytes:
    """``~command,OK[,name=value…]*CC\\r\\n``, or ``~command,ERROR*CC\\r\\n`` when not ``ok``."""
    fields = [f"{RESPONSE_START}{command}", OK, *attributes] if ok else [f"{RESPONSE_START}{command}", ERROR]
    return frame(FIELD_SEPARATOR.join(fields))


def split_checksum(line: str) -> tuple[str, str | None]:
    """(body, the two checksum characters or None when the line has no ``*``), ``\\r\\n`` removed."""
    body, sep, crc = line.partition(CHECKSUM_SEPARATOR)
    return body, (crc if sep else None)


def checksum_matches(body: str, crc: str) -> bool:
    """True if ``crc`` is the two hex digits of ``body``'s checksum."""
    try:
        return len(crc) == 2 and int(crc, 16) == checksum(body)
    except ValueError:
        return False


def split_frame(line: bytes) -> list[str] | None:
    """The fields of one frame (its ``\\r\\n`` removed), or None without a right checksum.

    The first field keeps its start character (``$RPY``, ``~version``).
    """
    body, crc = split_checksum(line.decode("latin-1"))
    if crc is None or not checksum_matches(body, crc):
        return None
    return body.split(FIELD_SEPARATOR)


def attributes(fields: Sequence[str]) -> dict[str, str]:
    """The ``name=value`` attributes of a response's fields (after ``~command,OK``)."""
    return dict(f.split(ATTRIBUTE_SEPARATOR, 1) for f in fields[2:] if ATTRIBUTE_SEPARATOR in f)
