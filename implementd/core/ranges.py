"""Accepted ranges of settings, declared once on the domain type they bound.

A :class:`Range` is an interval of finite numbers, closed on the high side and closed or open on
the low side, in the unit the operator writes (the key's unit: ``*_deg`` keys in degrees, the
rest SI, conventions.md). Domain types carry theirs as a class-level ``RANGES`` table keyed by
the setting's name (``BacksteppingGains.RANGES["k_y"]``, ``ImplementGeometry.RANGES["ts"]``);
the configuration file, the persisted state, the control socket, presets and scenarios read
them from there, so the same key is refused the same way wherever it is given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TypeGuard

from implementd.errors import ConfigError


@dataclass(frozen=True, slots=True)
class Range:
    """``[low, high]`` (``(low, high]`` when ``low_open``), in ``unit``."""

    low: float
    high: float
    unit: str = ""
    low_open: bool = False

    def __post_init__(self) -> None:
        if math.isnan(self.low) or math.isnan(self.high) or not self.low < self.high:
            raise ValueError(f"a range needs low < high, got [{self.low}, {self.high}]")

    def __contains__(self, value: object) -> bool:
        if not is_real(value):
            return False
        if not math.isfinite(value):
            return False
        above = value > self.low if self.low_open else value >= self.low
        return above and value <= self.high

    def __str__(self) -> str:
        """``(0, 10] 1/m``: as the refusals print it."""
        bracket = "(" if self.low_open else "["
        text = f"{bracket}{self.low:g}, {self.high:g}]"
        return f"{text} {self.unit}" if self.unit else text


def is_real(value: object) -> TypeGuard[float]:
    """An int or a float, not a bool (JSON and TOML numbers; ``True`` is not 1 here)."""
    return isinstance(value, int | float) and not isinstance(value, bool)


def positive_seconds(key: str, value: object) -> float:
    """A duration setting: a real number of seconds, finite and > 0 (ConfigError naming
    ``key`` otherwise)."""
    if not is_real(value):
        raise ConfigError(key, f"must be a number of seconds, got {value!r}")
    if not math.isfinite(value) or value <= 0.0:
        raise ConfigError(key, f"must be finite and > 0, got {value!r}")
    return float(value)


def require_within(key: str, value: float, low: float, high: float, *, unit: str = "") -> None:
    """Refuse (ConfigError naming ``key``) a ``value`` that is not finite in ``[low, high]``;
    ``unit`` is printed after the interval (``(SI)``)."""
    if not (math.isfinite(value) and low <= value <= high):
        note = f" ({unit})" if unit else ""
        raise ConfigError(key, f"must be within [{low:g}, {high:g}]{note}, got {value!r}")
