"""Reading numbers that people type: command-line values, CSV cells, fault arguments.

``float()`` accepts ``nan``, ``inf`` and ``-infinity``; a measurement or a setting never is one, so
every textual number in the project goes through :func:`finite_float`, which refuses both garbage
and non-finite values and says which it was (callers word the message for their input).
"""

from __future__ import annotations

import math


class NumberError(ValueError):
    """``text`` is not a finite number. ``is_number`` is True when it was one, but inf or nan."""

    def __init__(self, text: str, is_number: bool) -> None:
        super().__init__(f"{text!r} is {'not finite' if is_number else 'not a number'}")
        self.text = text
        self.is_number = is_number


def finite_float(text: str) -> float:
    """The finite float that ``text`` spells (surrounding white space allowed); NumberError otherwise."""
    try:
        value = float(text)
    except ValueError:
        raise NumberError(text, is_number=False) from None
    if not math.isfinite(value):
        raise NumberError(text, is_number=True)
    return value
