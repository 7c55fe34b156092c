"""Checks of settings shared by the configs (``VerifyConfig``, ``ViewConfig``, ``QPCConfig``, ``VOConfig``, the
route, the free-space raster, the map server): is a value a finite real number, and is it one in its range. A
setting out of range is refused with a ``SettingError`` (a ``ValueError``) that names it."""

from __future__ import annotations

import math
import numbers

import numpy as np

from .errors import SettingError


def finite(value) -> bool:
    """Whether ``value`` is a finite real number (not a bool, a string or None)."""
    return (isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
            and math.isfinite(value))


def check_number(name: str, value, integer: bool = False, low: float | None = None, low_allowed: bool = True,
                 high: float | None = None, shown=None) -> None:
    """``SettingError("{name} must be an integer / a finite number >= low (or in [low, high]), got ...")`` unless
    ``value`` is one (``low`` None: any finite value; ``low_allowed`` False: above ``low``; ``shown``: what the
    message shows instead of ``value``)."""
    number = isinstance(value, numbers.Integral if integer else numbers.Real) and not isinstance(value, bool)
    if (number and math.isfinite(value) and (low is None or (value >= low if low_allowed else value > low))
            and (high is None or value <= high)):
        return
    kind = "an integer" if integer else "a finite number"
    if high is not None:
        where = f" in {'[' if low_allowed else '('}{low}, {high}]"
    else:
        where = "" if low is None else f" {'>=' if low_allowed else '>'} {low}"
    raise SettingError(f"{name} must be {kind}{where}, got {value if shown is None else shown!r}")
