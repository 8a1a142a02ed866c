"""The live view in a real browser: headless Chromium loads the page and sees the face move."""

from __future__ import annotations

import os
import shutil
import threading
import time

import cv2
import numpy as np
import pytest

from cli_helpers import time_limit

from facecast.model.modelio import save_model
from facecast.net.loopback import encode, moving_params, running, source_of
from facecast.net.publisher import Publisher
from facecast.player.liveview import LiveView
from facecast.player.playback import Player
from facecast.player.sinks import ViewSink

CHROMIUM = os.environ.get("FACECAST_CHROMIUM", "/usr/bin/chromium")
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run"]


def _browser_or_skip() -> str:
    """The Chromium executable to drive, or skip saying why there is none."""
    try:
        from playwright.sync_api import sync_playwright  # noqa: F401
    except ImportError:
        pytest.skip("playwright is not installed (pip install -e '.[test]')")
    found = CHROMIUM if os.path.exists(CHROMIUM) else shutil.which("chromium")
    if not found:
        pytest.skip(f"no Chromium at {CHROMIUM} or on PATH (Debian: apt-get install chromium; "
                    ".ci/run installs it)")
    return found


@pytest.fixture(autouse=True)
def deadline():
    with time_limit(45):
        yield


def _decode_png(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).astype(np.int16)


def test_live_view_shows_a_moving_face_in_chromium(model, tmp_path):
    executable = _browser_or_skip()
    from playwright.sync_api import sync_playwright
    from facecast.model.modelio import load_model

    model_path = tmp_path / "talker.fcm"
    save_model(model, model_path)
    loaded = load_model(model_path)
    pose, c = moving_params(loaded, 100, seed=4)
    header, packets = encode(loaded, pose, c, kbps=6.0, intra_seconds=0.2)
    pub = Publisher(model_path, "tcp://127.0.0.1:*")
    view = LiveView(0)
    player = Player(pub.endpoint, cache_dir=tmp_path / "cache", sinks=[ViewSink(view)], size=(160, 128),
                    log=lambda text: None)
    stop = threading.Event()
    with running(pub, source_of(header, packets), loop=True):
        thread = threading.Thread(target=lambda: player.run(timeout_s=40, stop=stop), daemon=True)
        thread.start()
        try:
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path=executable, args=ARGS)
                try:
                    page = browser.new_page(viewport={"width": 640, "height": 480})
                    page.goto(view.url)
                    page.wait_for_function(
                        "() => { const i = document.querySelector('#face');"
                        " return i && i.complete && i.naturalWidth > 0; }", timeout=20000)
                    page.wait_for_function(
                        "() => { const e = document.querySelector('#state-model');"
                        " return e && e.textContent.length === 32; }", timeout=20000)
                    assert page.text_content("#state-model") == loaded.model_id
                    img = page.locator("#face")
                    box = img.bounding_box()
                    assert box["width"] == 160 and box["height"] == 128
                    shots = []
                    for _ in range(4):
                        shots.append(_decode_png(img.screenshot()))
                        time.sleep(0.3)
                finally:
                    browser.close()
        finally:
            stop.set()
            thread.join(10)
            view.close()
    # The face area: the middle of the canvas, where the model renders the face.
    h, w = shots[0].shape[:2]
    face = (slice(h // 4, 3 * h // 4), slice(w // 4, 3 * w // 4))
    diffs = [np.abs(a[face] - b[face]).mean() for a, b in zip(shots, shots[1:])]
    assert max(diffs) > 0.5, f"consecutive screenshots of the face are the same: {diffs}"
    # And it is a face, not a flat grey canvas.
    assert shots[0][face].std() > 10
