"""A scripted labeller uses the labelling page in headless Chromium.

It drags every one of the 68 points of each frame with the mouse to the frame's known
landmarks plus Gaussian noise, marks the frame done with the ``d`` key, and so on for the
first K frames (the frames the page chooses, in its order); then the next frame must come
with predicted points that are nearer the landmarks than the template. On the way it
zooms, undoes, reloads the page in the middle of a frame (the moved points must come
back) and restarts the server (the page must come back to the same frame); at the end
the labels folder must hold exactly the points placed. The synthetic talker (exact
landmarks) runs wherever Chromium does; GRID s1 (corpus landmarks) where it is present.
Needs Debian's chromium (installed by .ci/run) and playwright; skipped when either is
missing.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from facecast.corpus.reader import open_corpus, read_landmarks
from facecast.enrol.label import open_session, serve_in_thread
from facecast.enrol.labels import read_labels

from conftest import GRID_ROOT

CHROMIUM = Path("/usr/bin/chromium")
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]


@pytest.fixture(scope="module", autouse=True)
def browser_available():
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is missing (Debian's chromium, installed by .ci/run)")
    pytest.importorskip("playwright.sync_api", reason="playwright is not installed")


def nme(points, truth) -> float:
    truth = np.asarray(truth, np.float64)
    return float(np.linalg.norm(np.asarray(points) - truth, axis=1).mean()
                 / np.linalg.norm(truth[36] - truth[45]))


class Labeller:
    """Drives one page: reads where the points are, drags them, presses keys."""

    def __init__(self, page):
        self.page = page

    def frame_id(self) -> int:
        return int(self.page.get_attribute("body", "data-frame"))

    def points(self) -> np.ndarray:
        return np.array(self.page.evaluate("facecastLabel.points()"))

    def zoom(self) -> float:
        return float(self.page.evaluate("facecastLabel.zoom()"))

    def wait_ready(self, frame: int | None = None) -> None:
        if frame is None:
            self.page.wait_for_selector("body[data-ready='1']")
        else:
            self.page.wait_for_selector(f"body[data-ready='1'][data-frame='{frame}']")

    def wait_saved(self) -> None:
        self.page.wait_for_function("() => document.body.dataset.saving === '0' && "
                                    "document.body.dataset.dirty === '0'")

    def drag(self, i: int, target) -> None:
        """Drag point ``i`` with the mouse so that it lands on image position ``target``."""
        start = self.page.evaluate(f"facecastLabel.screenOf({i})")
        now = self.points()[i]
        z = self.zoom()
        end_x = start["x"] + (target[0] - now[0]) * z
        end_y = start["y"] + (target[1] - now[1]) * z
        mouse = self.page.mouse
        mouse.move(start["x"], start["y"])
        mouse.down()
        mouse.move((start["x"] + end_x) / 2, (start["y"] + end_y) / 2)
        mouse.move(end_x, end_y)
        mouse.up()

    def place(self, targets, only=None) -> None:
        for i in (range(68) if only is None else only):
            self.drag(i, targets[i])


def _scripted_session(labelling_factory, truth_of, noise: float, k: int, tmp_path, check_extra):
    """Run the scripted labeller; returns what it placed {(clip, frame): points} and the
    prediction errors it measured."""
    from playwright.sync_api import sync_playwright

    rng = np.random.default_rng(7)
    labelling = labelling_factory()
    server, _ = serve_in_thread(labelling, 0)
    placed, scores = {}, {}
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=ARGS)
            context = browser.new_context(viewport={"width": 1200, "height": 850})
            page = context.new_page()
            page.set_default_timeout(60_000)
            errors = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(f"http://127.0.0.1:{server.server_port}/")
            lab = Labeller(page)
            lab.wait_ready()
            session = labelling.session
            assert lab.frame_id() == session.order[0]
            # the shortcuts are listed on the page
            keys = page.inner_text("#shortcuts")
            for key in ("d", "s", "n / p", "Ctrl", "+ / - / 0"):
                assert key in keys
            for n in range(k + 1):
                frame = lab.frame_id()
                c = session.candidates[frame]
                truth = truth_of(c.clip, c.frame)
                shown = page.evaluate("facecastLabel.frame()")
                if n < k:
                    assert shown["source"] == "template"
                    assert np.allclose(lab.points(), shown["template"])
                else:
                    # the model of the K frames done predicts this one: wait for it, score it
                    page.wait_for_selector("body[data-source='predicted'][data-pending='0']")
                    predicted = lab.points()
                    scores = {"predicted": nme(predicted, truth),
                              "template": nme(page.evaluate("facecastLabel.frame()")["template"], truth)}
                    assert page.get_attribute("body", "data-model-frames") == str(k)
                targets = truth + rng.normal(0, noise, (68, 2))
                if n == 0:
                    # zoom with the keys and the wheel, and back to fit
                    fit = lab.zoom()
                    page.keyboard.press("+")
                    assert lab.zoom() == pytest.approx(fit * 1.25)
                    page.mouse.move(300, 300)
                    page.mouse.wheel(0, -200)
                    assert lab.zoom() > fit * 1.25
                    page.keyboard.press("0")
                    assert lab.zoom() == pytest.approx(fit)
                if n == 1:
                    # half the points, then a reload: the draft comes back as it was
                    lab.place(targets, only=range(34))
                    lab.wait_saved()
                    half = lab.points()
                    page.reload()
                    lab.wait_ready(frame)
                    assert page.get_attribute("body", "data-state") == "draft"
                    assert np.allclose(lab.points(), half, atol=1e-3)
                    lab.place(targets, only=range(34, 68))
                else:
                    lab.place(targets)
                assert np.allclose(lab.points(), targets, atol=0.02), \
                    np.abs(lab.points() - targets).max()
                if n == 0:
                    # undo takes back the last moves, one by one; redo brings them back
                    before = lab.points()
                    lab.drag(30, targets[30] + [12.0, -7.0])
                    lab.drag(8, targets[8] + [5.0, 5.0])
                    page.keyboard.press("Control+z")
                    assert np.allclose(lab.points()[8], targets[8], atol=0.02)
                    assert not np.allclose(lab.points()[30], targets[30], atol=1.0)
                    page.keyboard.press("Control+z")
                    assert np.allclose(lab.points(), before)
                    page.keyboard.press("Control+y")
                    page.keyboard.press("Control+z")
                    assert np.allclose(lab.points(), before)
                lab.wait_saved()
                placed[(c.clip, c.frame)] = lab.points()
                page.keyboard.press("d")
                page.wait_for_function(f"() => document.body.dataset.frame !== '{frame}' && "
                                       "document.body.dataset.ready === '1'")
                assert session.state_of(frame).state == "done"
            # skip the next one
            skipped = lab.frame_id()
            page.keyboard.press("s")
            page.wait_for_function(f"() => document.body.dataset.frame !== '{skipped}' && "
                                   "document.body.dataset.ready === '1'")
            current = lab.frame_id()
            assert page.get_attribute("body", "data-done") == str(k + 1)
            check_extra(labelling, lab)
            browser.close()
            assert not errors, errors
    finally:
        server.shutdown()
        server.server_close()
        labelling.predictor.stop()

    # a restart of the server comes back to the same frame, with the same states
    again = labelling_factory()
    server, _ = serve_in_thread(again, 0)
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=ARGS)
            page = browser.new_page(viewport={"width": 1200, "height": 850})
            page.set_default_timeout(60_000)
            page.goto(f"http://127.0.0.1:{server.server_port}/")
            lab = Labeller(page)
            lab.wait_ready(current)
            assert page.get_attribute("body", "data-done") == str(k + 1)
            assert again.session.state_of(skipped).state == "skip"
            # the previous frame (p) is the skipped one; before it a done one, its points saved
            page.keyboard.press("p")
            lab.wait_ready(skipped)
            page.keyboard.press("p")
            lab.wait_ready()
            done_frame = lab.frame_id()
            c = again.session.candidates[done_frame]
            assert page.get_attribute("body", "data-source") == "saved"
            assert np.allclose(lab.points(), placed[(c.clip, c.frame)], atol=1e-3)
            browser.close()
    finally:
        server.shutdown()
        server.server_close()
        again.predictor.stop()

    labels = read_labels(again.session.folder)
    assert list(labels) == list(placed)
    for key, points in placed.items():
        assert np.allclose(labels[key], points, atol=1e-3)
    return placed, scores


def test_scripted_labeller_on_the_synthetic_talker(synthetic_root, tmp_path):
    """Measured: the frame after the first 5 predicted to 0.013 nme (the labels' own 0.5 px
    of noise is about 0.012), the template in the face box 0.125."""
    corpus = open_corpus(synthetic_root)
    truth = {c.name: read_landmarks(c).astype(np.float64) for c in corpus.clips}
    folder = tmp_path / "labels"

    def factory():
        return open_session([synthetic_root], folder, progress=False)

    def nothing(labelling, lab):
        pass

    placed, scores = _scripted_session(factory, lambda clip, frame: truth[clip][frame], 0.5, 5,
                                       tmp_path, nothing)
    assert len(placed) == 6
    assert scores["predicted"] < min(0.03, scores["template"] / 4), scores


@pytest.mark.corpus
@pytest.mark.skipif(not (GRID_ROOT / "video").is_dir(), reason="needs ../shared/data/grid-s1")
def test_scripted_labeller_on_grid(tmp_path):
    """Three GRID clips, the corpus landmarks plus 1 px of noise as the labels. Measured:
    the frame after the first 5 predicted to 0.022 nme against the template's 0.042 (the
    labels' own noise is about 0.018); asserted: below 0.035 and below the template's.
    The next frames, predicted in the background while the labeller works, do as well:
    asserted through the HTTP interface, median below the template's median."""
    import json
    import urllib.request

    corpus = open_corpus(GRID_ROOT, clips=3)
    truth = {c.name: read_landmarks(c).astype(np.float64) for c in corpus.clips}
    folder = tmp_path / "labels"
    ahead = {}

    def factory():
        return open_session([c.video for c in corpus.clips], folder, progress=False)

    def check_ahead(labelling, lab):
        # the frames after the one on show, predicted ahead (PREFETCH) by the model of 6
        s = labelling.session
        assert labelling.predictor.wait_idle(120)
        port = lab.page.url.split(":")[2].split("/")[0]
        for i in [j for j in s.order if s.state_of(j).state == "todo"][:3]:
            view = json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/api/frames/{i}"))
            real = truth[view["clip"]][view["frame"]]
            ahead[i] = (nme(view["points"], real), nme(view["template"], real), view["source"])
        assert labelling.predictor.wait_idle(120)

    _, scores = _scripted_session(factory, lambda clip, frame: truth[clip][frame], 1.0, 5,
                                       tmp_path, check_ahead)
    assert scores["predicted"] < min(0.035, scores["template"]), scores
    predicted = [a for a, _, source in ahead.values() if source == "predicted"]
    assert len(predicted) >= 1
    assert np.median(predicted) < np.median([t for _, t, _ in ahead.values()]), ahead
