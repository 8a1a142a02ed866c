"""``facecast perceptual report``: the paper's Figure 3 from the stored answers.

For each degradation and test: the mean matched level over every answer (all
participants who had that degradation, every repetition), and +-2 standard errors
of that mean, as the paper's error bars.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

from facecast.perceptual import store
from facecast.perceptual.plot import figure3, mean_se


def run_report(db_path: str | Path, out_dir: str | Path) -> dict:
    """Write ``report.csv``, ``answers.csv`` and ``report.png`` to ``out_dir``."""
    db_path = Path(db_path)
    if not db_path.is_file():
        raise store.StoreError(f"{db_path}: no such answer database")
    conn = store.connect(db_path)
    try:
        rows = store.answers(conn)
        n_participants = conn.execute("SELECT COUNT(*) FROM participants").fetchone()[0]
    finally:
        conn.close()
    if not rows:
        raise store.StoreError(f"{db_path}: no answers yet")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = []
    keys = list(dict.fromkeys((r["degradation"], r["test"]) for r in rows))
    for degradation, test in keys:
        mine = [r for r in rows if r["degradation"] == degradation and r["test"] == test]
        mean, se = mean_se(r["level"] for r in mine)
        summary.append({"degradation": degradation, "test": test, "label": mine[0]["label"],
                        "variance_share": mine[0]["variance_share"], "series": "viewers",
                        "n": len(mine), "participants": len({r["participant"] for r in mine}),
                        "mean": mean, "se": se,
                        "low": None if se is None else mean - 2 * se,
                        "high": None if se is None else mean + 2 * se})
    _write(out / "report.csv", summary)
    _write(out / "answers.csv", rows)
    png = figure3(summary, out / "report.png",
                  f"Equivalence test: matched degradation level per test ({len(rows)} answers, "
                  f"{n_participants} participants, +-2 SE)", "series")
    result = {"answers": len(rows), "participants": n_participants,
              "csv": str(out / "report.csv"), "png": str(png)}
    (out / "report.json").write_text(json.dumps(result, indent=1))
    return result


def _write(path: Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
