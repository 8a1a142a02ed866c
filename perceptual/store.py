"""The answers of the equivalence test, in SQLite (stdlib ``sqlite3``).

One database holds one study: its tests (which movies, with labels and the share
of variance each keeps), its participants (each with one degradation, as in the
paper, where five viewers took each of the four) and every trial of every
participant, created in a random order when the participant starts and filled in
answer by answer. Every answer is committed as it is given, so a closed tab loses
nothing and a participant resumes at the first trial not yet answered.

WAL journal and one connection per request (``connect``) let several participants
answer at once; writes take the lock with ``BEGIN IMMEDIATE``.
"""

from __future__ import annotations

import secrets
import sqlite3
import time
from pathlib import Path

import numpy as np

from facecast.perceptual.movies import PerceptualError

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS tests (
    key TEXT PRIMARY KEY, label TEXT NOT NULL, kind TEXT NOT NULL, value REAL NOT NULL,
    variance_share REAL, position INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS participants (
    id TEXT PRIMARY KEY, name TEXT NOT NULL, degradation TEXT NOT NULL, created REAL NOT NULL);
CREATE TABLE IF NOT EXISTS trials (
    participant TEXT NOT NULL REFERENCES participants(id), position INTEGER NOT NULL,
    test TEXT NOT NULL REFERENCES tests(key), repetition INTEGER NOT NULL, clip TEXT NOT NULL,
    start_level REAL NOT NULL, level REAL, answered REAL, seconds REAL, moves INTEGER,
    PRIMARY KEY (participant, position));
"""


class StoreError(PerceptualError):
    """The answer database is unusable, or a request to it is invalid; the message says why."""


def connect(path: str | Path) -> sqlite3.Connection:
    """A connection to the study database at ``path`` (created with its tables if new)."""
    try:
        conn = sqlite3.connect(str(path), timeout=30.0, isolation_level=None)
        conn.row_factory = sqlite3.Row
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA foreign_keys=ON")
        conn.executescript(SCHEMA)
    except sqlite3.DatabaseError as exc:
        raise StoreError(f"{path}: not a usable answer database: {exc}") from None
    return conn


def init_study(conn: sqlite3.Connection, tests: list[dict], meta: dict) -> None:
    """Record the study's tests (key, label, kind, value, variance_share) and facts.

    A database already holding a study with other tests is refused: answers to
    different movies must not be pooled.
    """
    conn.execute("BEGIN IMMEDIATE")
    try:
        old = [r["key"] for r in conn.execute("SELECT key FROM tests ORDER BY position")]
        new = [t["key"] for t in tests]
        if old and old != new:
            raise StoreError(f"the database holds a study of tests {', '.join(old)}; this one has "
                             f"{', '.join(new)}: use another --db")
        old_model = conn.execute("SELECT value FROM meta WHERE key='model_id'").fetchone()
        if old_model and old_model[0] != meta.get("model_id"):
            raise StoreError(f"the database holds answers about model {old_model[0]}, not "
                             f"{meta.get('model_id')}: use another --db")
        if not old:
            conn.executemany(
                "INSERT INTO tests (key, label, kind, value, variance_share, position) "
                "VALUES (?, ?, ?, ?, ?, ?)",
                [(t["key"], t["label"], t["kind"], t["value"], t.get("variance_share"), i)
                 for i, t in enumerate(tests)])
        for key, value in meta.items():
            conn.execute("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", (key, str(value)))
        conn.execute("COMMIT")
    except BaseException:
        conn.execute("ROLLBACK")
        raise


def new_participant(conn: sqlite3.Connection, name: str, degradations: list[str], clips: list[str],
                    repetitions: int, n_levels: int, seed: int | None = None) -> dict:
    """Create a participant with every trial in a fresh random order; returns id and degradation.

    The degradation is the one of ``degradations`` taken by the fewest participants
    so far (so viewers spread evenly over them, as in the paper). Repetition r of a
    test shows clip r (mod the number of clips); each trial's slider starts at a
    random level, so the first position cannot steer the answer.
    """
    rng = np.random.default_rng(seed)
    pid = secrets.token_hex(8)
    conn.execute("BEGIN IMMEDIATE")
    try:
        tests = [r["key"] for r in conn.execute("SELECT key FROM tests ORDER BY position")]
        if not tests:
            raise StoreError("the database has no tests: start it with `facecast perceptual serve`")
        counts = dict(conn.execute("SELECT degradation, COUNT(*) FROM participants GROUP BY degradation")
                      .fetchall())
        degradation = min(degradations, key=lambda d: (counts.get(d, 0), degradations.index(d)))
        trials = [(t, r) for t in tests for r in range(repetitions)]
        order = rng.permutation(len(trials))
        conn.execute("INSERT INTO participants (id, name, degradation, created) VALUES (?, ?, ?, ?)",
                     (pid, name[:80], degradation, time.time()))
        conn.executemany(
            "INSERT INTO trials (participant, position, test, repetition, clip, start_level) "
            "VALUES (?, ?, ?, ?, ?, ?)",
            [(pid, pos, trials[k][0], trials[k][1], clips[trials[k][1] % len(clips)],
              float(rng.integers(0, n_levels)) / (n_levels - 1))
             for pos, k in enumerate(order)])
        conn.execute("COMMIT")
    except BaseException:
        conn.execute("ROLLBACK")
        raise
    return {"id": pid, "degradation": degradation, "total": len(trials)}


def participant(conn: sqlite3.Connection, pid: str) -> sqlite3.Row:
    row = conn.execute("SELECT * FROM participants WHERE id=?", (pid,)).fetchone()
    if row is None:
        raise StoreError(f"participant {pid!r}: unknown")
    return row


def progress(conn: sqlite3.Connection, pid: str) -> dict:
    """How far ``pid`` has got, and the next trial (None when done)."""
    participant(conn, pid)
    total, answered = conn.execute(
        "SELECT COUNT(*), COUNT(level) FROM trials WHERE participant=?", (pid,)).fetchone()
    row = conn.execute("SELECT * FROM trials WHERE participant=? AND level IS NULL "
                       "ORDER BY position LIMIT 1", (pid,)).fetchone()
    return {"total": total, "answered": answered, "next": dict(row) if row else None}


def answer(conn: sqlite3.Connection, pid: str, position: int, level: float,
           seconds: float | None = None, moves: int | None = None) -> None:
    """Store the answer to trial ``position``; answering a trial twice keeps the first answer."""
    if not (isinstance(level, (int, float)) and 0.0 <= float(level) <= 1.0):
        raise StoreError(f"level: must be a number in [0, 1], got {level!r}")
    conn.execute("BEGIN IMMEDIATE")
    try:
        participant(conn, pid)
        row = conn.execute("SELECT level FROM trials WHERE participant=? AND position=?",
                           (pid, int(position))).fetchone()
        if row is None:
            raise StoreError(f"trial {position}: participant {pid} has no such trial")
        if row["level"] is None:
            conn.execute("UPDATE trials SET level=?, answered=?, seconds=?, moves=? "
                         "WHERE participant=? AND position=?",
                         (float(level), time.time(), seconds, moves, pid, int(position)))
        conn.execute("COMMIT")
    except BaseException:
        conn.execute("ROLLBACK")
        raise


def answers(conn: sqlite3.Connection) -> list[dict]:
    """Every answered trial, with its test's label and its participant's degradation."""
    rows = conn.execute(
        "SELECT t.participant, p.degradation, t.test, s.label, s.variance_share, s.position AS "
        "test_position, t.repetition, t.clip, t.level, t.start_level, t.seconds, t.moves "
        "FROM trials t JOIN participants p ON p.id = t.participant JOIN tests s ON s.key = t.test "
        "WHERE t.level IS NOT NULL ORDER BY p.degradation, s.position, t.participant, t.position")
    return [dict(r) for r in rows]
