"""Optional dependencies of single features (the lean companion install has none of them)."""

from __future__ import annotations

import importlib
from typing import Any

from agent.core.errors import MissingExtra


def require_extra(module: str, extra: str, what: str) -> Any:
    """Import ``module`` or raise :class:`MissingExtra` naming the extra that brings it."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise MissingExtra(module, extra, what) from exc
