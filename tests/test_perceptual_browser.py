"""A scripted participant plays a whole session of the equivalence test in headless Chromium.

Loads the page, starts, moves the slider with the keyboard, presses Match for all 21
trials, reloads the page midway and resumes; then the answers must be in the
database exactly as given, and the report must plot them. Needs Debian's chromium
(installed by .ci/run) and playwright; skipped with the reason when either is missing.
"""

from __future__ import annotations

import csv
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from facecast.perceptual import store
from facecast.perceptual.media import prepare_media
from facecast.perceptual.movies import parse_tests, variance_share
from facecast.perceptual.report import run_report
from facecast.perceptual.server import Study, serve_in_thread

CHROMIUM = Path("/usr/bin/chromium")
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]
TESTS = ["t1", "t2", "t3", "t4", "t6", "t8", "t12"]
LEVELS = 5


@pytest.fixture(scope="module")
def study(tmp_path_factory, full_model, synthetic_root):
    model = full_model
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is missing (Debian's chromium, installed by .ci/run)")
    pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    root = tmp_path_factory.mktemp("perceptual-browser")
    specs = parse_tests([t for t in TESTS], model)
    db = root / "answers.sqlite"
    conn = store.connect(db)
    store.init_study(conn, [{"key": s.key, "label": s.label(model), "kind": s.kind, "value": s.value,
                             "variance_share": variance_share(model, int(s.value))} for s in specs],
                     {"model_id": model.model_id})
    conn.close()
    from facecast.corpus.reader import open_corpus
    corpus = open_corpus(synthetic_root)
    names = ["gaussian_blur", "temporal_warp"]
    catalogue = prepare_media(model, corpus, specs, names, root / "media", n_clips=1,
                              n_levels=LEVELS, max_frames=8, progress=False)
    return Study(db, root / "media", catalogue, names, repetitions=3)


def test_scripted_participant_plays_a_whole_session(study, tmp_path):
    from playwright.sync_api import sync_playwright

    server, _ = serve_in_thread(study, 0)
    url = f"http://127.0.0.1:{server.server_port}/"
    given = {}                         # trial position -> level the participant chose
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=ARGS)
            page = browser.new_context().new_page()
            page.set_default_timeout(10_000)
            page.goto(url)
            page.wait_for_selector("body[data-state=intro]")
            assert page.locator("#intro").is_visible()
            page.fill("#name", "scripted participant")
            page.click("#start")
            pid = None
            for k in range(study.total):
                page.wait_for_selector(f"body[data-state=trial][data-answered='{k}']")
                if k == 0:
                    pid = page.evaluate("localStorage.getItem('facecast-perceptual-participant')")
                    assert pid and f"p={pid}" in page.url
                    # the movies are drawn: the test canvas is no longer blank
                    page.wait_for_function(
                        "() => { const c = document.getElementById('test-movie');"
                        " const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;"
                        " return d.some((v, i) => i % 4 === 3 && v > 0); }")
                if k == 10:                 # the tab is reloaded: it must resume at trial 11
                    page.reload()
                    page.wait_for_selector(f"body[data-state=trial][data-answered='{k}']")
                    assert page.locator("#trial-number").inner_text() == str(k + 1)
                position = int(page.get_attribute("body", "data-position"))
                # slide fully left ("spoil more") and back right by k mod LEVELS steps
                steps = k % LEVELS
                page.focus("#slider")
                page.keyboard.press("Home")
                for _ in range(steps):
                    page.keyboard.press("ArrowRight")
                given[position] = 1.0 - steps / (LEVELS - 1)
                page.click("#match")
            page.wait_for_selector("body[data-state=done]")
            assert page.locator("#done").is_visible()
            browser.close()
    finally:
        server.shutdown()
        server.server_close()

    conn = sqlite3.connect(study.db_path)
    rows = conn.execute("SELECT position, level, test, moves FROM trials WHERE participant=?",
                        (pid,)).fetchall()
    conn.close()
    assert len(rows) == study.total == 21
    assert {pos: level for pos, level, _, _ in rows} == pytest.approx(given)
    # every test shown three times, in an order that is not the tests' own
    tests = [t for _, _, t, _ in sorted(rows)]
    assert sorted(tests.count(t) for t in set(tests)) == [3] * 7
    assert tests != sorted(tests, key=TESTS.index)

    result = run_report(study.db_path, tmp_path / "report")
    assert result["answers"] == 21
    assert Path(result["png"]).stat().st_size > 10_000
    with open(result["csv"]) as f:
        report = list(csv.DictReader(f))
    by_test = {}
    for (pos, level, test, _) in rows:
        by_test.setdefault(test, []).append(level)
    assert len(report) == 7
    for r in report:
        assert float(r["mean"]) == pytest.approx(np.mean(by_test[r["test"]]))
        assert int(r["n"]) == 3
