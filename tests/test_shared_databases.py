"""Robot services that share a data folder open its SQLite files at the same moment.

A fresh clone's run of ``tests/test_fleet.py`` lost its second service at start-up: both opened
``intents.sqlite`` together, and switching the new file to WAL answered "database is locked"
at once (SQLite does not wait in its busy handler there). Here six connections open one fresh
file at the same instant, 60 times over; sqlite3 releases the GIL, so the opens really race.
Before the fix, 6 and 7 of 60 rounds had a failed open (intent store, task queue).
"""

from __future__ import annotations

import sqlite3
import threading
from pathlib import Path

import pytest

from controller.intent_store import IntentStore
from controller.task_queue import TaskQueue

OPENERS = 6
ROUNDS = 60


@pytest.mark.parametrize("kind", [IntentStore, TaskQueue], ids=["intent-store", "task-queue"])
def test_many_openers_of_one_fresh_file_all_succeed(kind, tmp_path: Path) -> None:  # noqa: ANN001
    failed: list[str] = []
    for k in range(ROUNDS):
        path = tmp_path / f"round-{k}" / "shared.sqlite"
        path.parent.mkdir()
        barrier = threading.Barrier(OPENERS)
        opened: list[object] = []

        def opener(path: Path = path, barrier: threading.Barrier = barrier, opened: list[object] = opened) -> None:
            barrier.wait()
            try:
                opened.append(kind(path))
            except Exception as err:  # noqa: BLE001 - collected, asserted below
                failed.append(f"round {k}: {err!r}")

        threads = [threading.Thread(target=opener) for _ in range(OPENERS)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=30.0)
        for db in opened:
            db.close()
    assert not failed, failed[:3]
    with sqlite3.connect(tmp_path / "round-0" / "shared.sqlite") as conn:  # what the openers left
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert conn.execute("PRAGMA user_version").fetchone()[0] >= 1
