"""One error hierarchy for EWR.

Every error says what is wrong, where, and (where it helps) what to do, e.g.
``configs/uav.toml: [uav] unknown key 'v_a' (did you mean 'airspeed_m_s'?)``.
"""

from __future__ import annotations

import enum
from typing import Any


class Reason(enum.Enum):
    CONFIG = "config"
    INPUT = "input"
    WIND_LOG = "wind_log"
    GRAPH = "graph"
    SCENARIO = "scenario"
    PLANNER = "planner"
    PROTOCOL = "protocol"


class EwrError(Exception):
    """Root of every error EWR raises on purpose."""

    reason: Reason = Reason.INPUT

    def __init__(self, message: str, reason: Reason | None = None):
        super().__init__(message)
        if reason is not None:
            self.reason = reason


class ConfigError(EwrError, ValueError):
    reason = Reason.CONFIG


class MissingExtra(EwrError, ImportError):
    """An optional dependency of one feature is not installed (the lean companion install has none)."""

    reason = Reason.CONFIG

    def __init__(self, module: str, extra: str, what: str):
        super().__init__(f"{what} needs the optional package '{module}', which is not installed: "
                         f"pip install 'ewr[{extra}]'")
        self.module, self.extra = module, extra


def require_extra(module: str, extra: str, what: str) -> Any:
    """Import ``module`` or raise :class:`MissingExtra` naming the extra that brings it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise MissingExtra(module, extra, what) from exc


class InputError(EwrError, ValueError):
    """Bad data handed to the core (NaN wind, negative length, ...)."""

    reason = Reason.INPUT


class WindLogError(EwrError, ValueError):
    reason = Reason.WIND_LOG


class GraphError(EwrError, ValueError):
    reason = Reason.GRAPH


class ScenarioError(EwrError, ValueError):
    reason = Reason.SCENARIO
