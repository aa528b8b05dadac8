"""The campaign's results store: one SQLite file in the output folder, one row per finished trial.

Rows are keyed by (config fingerprint, trial key) and appended as trials finish, each in its own
transaction (WAL journal, so a reader such as a second ``ewr campaign --resume`` or a notebook never
blocks the writer and a killed process loses at most the trial it was running). A trial already stored
is never stored twice (``INSERT OR IGNORE`` on the primary key): resuming on another engine or machine
cannot duplicate a row. Summaries, tables, CSV and figures are computed from what the store holds.
"""

from __future__ import annotations

import json
import sqlite3
import time
from pathlib import Path
from typing import Iterable

from agent.core.errors import ConfigError

STORE = "trials.sqlite"
SCHEMA_VERSION = 1

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (name TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS trials (
    fingerprint TEXT NOT NULL,
    key TEXT NOT NULL,
    experiment TEXT NOT NULL,
    row_json TEXT NOT NULL,
    engine TEXT NOT NULL,
    finished_unix_s REAL NOT NULL,
    PRIMARY KEY (fingerprint, key)
);
"""


class ResultStore:
    """Append-only trial rows in ``path`` (created if absent)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            self.db = sqlite3.connect(str(self.path), timeout=30.0, isolation_level=None)
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute("PRAGMA synchronous=NORMAL")
            self.db.executescript(_SCHEMA)
            v = self.get_meta("schema_version")
            if v is None:
                self.set_meta("schema_version", str(SCHEMA_VERSION))
            elif v != str(SCHEMA_VERSION):
                raise ConfigError(f"{self.path}: results store schema version {v}, this ewr reads {SCHEMA_VERSION}")
        except sqlite3.DatabaseError as exc:
            raise ConfigError(f"{self.path}: not a campaign results store ({exc})") from exc

    def close(self) -> None:
        self.db.close()

    def __enter__(self) -> ResultStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- metadata
    def get_meta(self, name: str) -> str | None:
        r = self.db.execute("SELECT value FROM meta WHERE name = ?", (name,)).fetchone()
        return None if r is None else r[0]

    def set_meta(self, name: str, value: str) -> None:
        self.db.execute("INSERT OR REPLACE INTO meta (name, value) VALUES (?, ?)", (name, value))

    def fingerprints(self) -> list[str]:
        return [r[0] for r in self.db.execute("SELECT DISTINCT fingerprint FROM trials ORDER BY fingerprint")]

    # ---- trials
    def append(self, fingerprint: str, row: dict, engine: str = "") -> bool:
        """Store one finished trial (committed at once); False if that trial was already stored."""
        cur = self.db.execute(
            "INSERT OR IGNORE INTO trials (fingerprint, key, experiment, row_json, engine, finished_unix_s) "
            "VALUES (?, ?, ?, ?, ?, ?)",
            (fingerprint, row["key"], row["experiment"], json.dumps(row), engine, time.time()))
        return cur.rowcount == 1

    def append_many(self, fingerprint: str, rows: Iterable[dict], engine: str = "") -> int:
        """Store several rows in one transaction (an import); returns how many were new."""
        n = 0
        self.db.execute("BEGIN")
        try:
            for r in rows:
                n += self.append(fingerprint, r, engine)
            self.db.execute("COMMIT")
        except BaseException:
            self.db.execute("ROLLBACK")
            raise
        return n

    def keys(self, fingerprint: str) -> set[str]:
        return {r[0] for r in self.db.execute("SELECT key FROM trials WHERE fingerprint = ?", (fingerprint,))}

    def rows(self, fingerprint: str) -> dict[str, dict]:
        """Every stored row of one configuration, keyed by trial key."""
        return {k: json.loads(j) for k, j in self.db.execute(
            "SELECT key, row_json FROM trials WHERE fingerprint = ? ORDER BY key", (fingerprint,))}

    def count(self, fingerprint: str | None = None) -> int:
        if fingerprint is None:
            return int(self.db.execute("SELECT COUNT(*) FROM trials").fetchone()[0])
        return int(self.db.execute("SELECT COUNT(*) FROM trials WHERE fingerprint = ?", (fingerprint,)).fetchone()[0])
