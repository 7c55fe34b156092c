"""argparse types shared by the commands: numbers refused as usage errors (exit status 2, the option named) when
they would mean no work, divide by zero or loop for ever, before any work starts."""

from __future__ import annotations

import argparse
import math
from typing import Callable


def whole_number_at_least(low: int) -> Callable[[str], int]:
    """An argparse type: a whole number >= ``low``."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
        return value

    return parse


positive_int = whole_number_at_least(1)   # a count or a limit


def positive_float(text: str) -> float:
    """An argparse type: a finite number > 0 (a duration, a height)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value
