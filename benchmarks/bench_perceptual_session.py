"""A scripted session of ``facecast perceptual serve`` on GRID s1: preparation time, media
size, and how long each trial takes to load in headless Chromium.

Renders the study of the paper's seven tests (t = 1 ... 217 of out/perceptual/m100-t217.fcm,
three held-out clips, the four degradations at 21 levels), serves it on 127.0.0.1, and plays
all 21 trials as a scripted participant (the answers are the script's, not a viewer's:
this measures the tool, not faces). Prints one JSON object; ``--docs`` saves a screenshot
of the first trial as docs/perceptual-page.png.

    python benchmarks/bench_perceptual_session.py --docs
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import CORPUS, OUT, ROOT, need_corpus  # noqa: E402

ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--corpus", type=Path, default=CORPUS)
    ap.add_argument("--model", type=Path, default=ROOT / "out" / "perceptual" / "m100-t217.fcm")
    ap.add_argument("--out", type=Path, default=OUT / "perceptual-session")
    ap.add_argument("--docs", action="store_true")
    args = ap.parse_args()

    from playwright.sync_api import sync_playwright

    from facecast.model.modelio import load_model
    from facecast.corpus.reader import open_corpus
    from facecast.perceptual import store
    from facecast.perceptual.media import prepare_media
    from facecast.perceptual.movies import PAPER_TESTS, parse_tests, variance_share
    from facecast.perceptual.server import Study, serve_in_thread
    from facecast.plugins.degradations import PAPER_ORDER

    model = load_model(args.model)
    corpus = open_corpus(need_corpus(args.corpus))
    specs = parse_tests(list(PAPER_TESTS), model)
    if args.out.exists():
        shutil.rmtree(args.out)
    args.out.mkdir(parents=True)
    db = args.out / "session.sqlite"
    conn = store.connect(db)
    store.init_study(conn, [{"key": s.key, "label": s.label(model), "kind": s.kind, "value": s.value,
                             "variance_share": variance_share(model, int(s.value))} for s in specs],
                     {"model_id": model.model_id})
    conn.close()
    start = time.perf_counter()
    catalogue = prepare_media(model, corpus, specs, list(PAPER_ORDER), args.out / "media")
    prep = time.perf_counter() - start
    media_bytes = sum(p.stat().st_size for p in (args.out / "media").glob("*.jpg"))
    study = Study(db, args.out / "media", catalogue, list(PAPER_ORDER))
    server, _ = serve_in_thread(study, 0)
    url = f"http://127.0.0.1:{server.server_port}/"
    loads = []
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=ARGS)
            page = browser.new_context(viewport={"width": 900, "height": 620}).new_page()
            page.set_default_timeout(60_000)
            session_start = time.perf_counter()
            page.goto(url)
            page.wait_for_selector("body[data-state=intro]")
            page.click("#start")
            for k in range(study.total):
                t0 = time.perf_counter()
                page.wait_for_selector(f"body[data-state=trial][data-answered='{k}']")
                position = page.get_attribute("body", "data-position")
                page.wait_for_selector(f"body[data-loaded='{position}']")
                loads.append(time.perf_counter() - t0)
                if k == 0:
                    page.wait_for_timeout(1000)
                    page.screenshot(path=str(args.out / "page.png"))
                page.focus("#slider")
                page.keyboard.press("ArrowRight")
                page.click("#match")
            page.wait_for_selector("body[data-state=done]")
            session = time.perf_counter() - session_start
            browser.close()
    finally:
        server.shutdown()
        server.server_close()
    if args.docs:
        shutil.copy(args.out / "page.png", ROOT / "docs" / "perceptual-page.png")
    print(json.dumps({"prepare_seconds": round(prep, 1), "strips": len(list((args.out / "media").glob("*.jpg"))),
                      "media_mb": round(media_bytes / 1e6, 1),
                      "trial_load_seconds_median": round(statistics.median(loads), 3),
                      "trial_load_seconds_max": round(max(loads), 3),
                      "scripted_session_seconds": round(session, 1), "trials": study.total}))


if __name__ == "__main__":
    main()
