"""The agent's flight log: JSONL, one record per line, flushed as written (``ewr replay`` reads it)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


class FlightLog:
    """JSONL, one record per line, flushed as written (nothing already written is lost on a crash)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._fh = None  # opened on the first record

    def write(self, record: dict) -> None:
        if self._fh is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = self.path.open("a", buffering=1)
        self._fh.write(json.dumps(record, allow_nan=False, default=_json_default) + "\n")
        self._fh.flush()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o).__name__)
