"""Validation helpers for parameter dataclasses (pure; raise ConfigError naming the key)."""

from __future__ import annotations

import math

from agent.core.errors import ConfigError


def check(cond: bool, key: str, msg: str) -> None:
    """Raise ``ConfigError('<key>: <msg>')`` unless ``cond``; used in ``__post_init__``."""
    if not cond:
        raise ConfigError(f"{key}: {msg}")


def check_finite_range(key: str, value: float, lo: float = -math.inf, hi: float = math.inf,
                       lo_open: bool = False) -> None:
    ok = isinstance(value, (int, float)) and math.isfinite(value)
    ok = ok and (value > lo if lo_open else value >= lo) and value <= hi
    if not ok:
        lo_s = f"> {lo}" if lo_open else f">= {lo}"
        raise ConfigError(f"{key}: {value!r} is out of range (must be finite, {lo_s}, <= {hi})")
