"""Switching a SQLite file to WAL while other processes may be opening it at the same moment.

Two robot services that share a data folder open its intent database and its task queue
together when they start. Changing the journal mode needs an exclusive lock; when another
connection is switching it or writing its schema at that moment, SQLite answers "database is
locked" at once instead of waiting in its busy handler (waiting could deadlock: the switch
already holds a shared lock), and the second service died at start-up with that error.
"""

from __future__ import annotations

import sqlite3
import time

__all__ = ["enable_wal"]


def enable_wal(conn: sqlite3.Connection, timeout_s: float) -> str:
    """Switch ``conn``'s database to WAL, retrying a "locked" answer for up to ``timeout_s``.

    Returns:
        The journal mode SQLite reports afterwards (``"wal"``, or what the file system allows).

    Raises:
        sqlite3.OperationalError: still locked after ``timeout_s``, or another error.
    """
    deadline = time.monotonic() + timeout_s
    delay_s = 0.002
    while True:
        try:
            return str(conn.execute("PRAGMA journal_mode=WAL").fetchone()[0])
        except sqlite3.OperationalError as err:
            if "locked" not in str(err) or time.monotonic() + delay_s > deadline:
                raise
        time.sleep(delay_s)
        delay_s = min(2.0 * delay_s, 0.05)
