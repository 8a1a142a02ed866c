"""The labelling page without a browser: frame choice, the template, the session's
resumption, the predictions, and its HTTP interface under hostile input.

The synthetic talker (exact landmarks) runs everywhere; GRID s1 (its corpus landmarks
standing in for the labeller) where it is present.
"""

from __future__ import annotations

import json
import socket
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from facecast.corpus.reader import open_corpus, read_landmarks
from facecast.enrol import label as label_module
from facecast.enrol.label import open_session, serve_in_thread
from facecast.enrol.label_frames import choose_candidates, farthest_point_order, find_videos
from facecast.enrol.label_predict import template_points
from facecast.enrol.label_session import SESSION_NAME
from facecast.enrol.label_template import MIRROR, TEMPLATE, template_in_box
from facecast.enrol.labels import read_labels
from facecast.errors import CorpusError
from facecast.model.procrustes import generalised_procrustes

from cli_helpers import run_cli
from conftest import GRID_ROOT

def grid(test):
    """A test on GRID s1, skipped where the corpus is not."""
    present = (GRID_ROOT / "video").is_dir()
    return pytest.mark.corpus(pytest.mark.skipif(not present, reason="needs ../shared/data/grid-s1")(test))


def nme(points, truth) -> float:
    """Mean point error over the outer eye corners' distance (points 36, 45)."""
    truth = np.asarray(truth, np.float64)
    return float(np.linalg.norm(np.asarray(points) - truth, axis=1).mean()
                 / np.linalg.norm(truth[36] - truth[45]))


# ---------------------------------------------------------------- frame choice

def test_farthest_point_order_takes_one_of_each_cluster_first():
    # Five clusters of 50, 20, 10, 5 and 2 frames, in time order: the first five picks
    # are one of each, the first five frames in time are all of the first cluster.
    rng = np.random.default_rng(1)
    centres = rng.normal(0, 10, (5, 16))
    labels = np.repeat(np.arange(5), [50, 20, 10, 5, 2])
    x = centres[labels] + rng.normal(0, 0.3, (len(labels), 16))
    order = farthest_point_order(x)
    assert sorted(order) == list(range(len(x)))
    assert sorted(labels[order[:5]]) == [0, 1, 2, 3, 4]
    assert set(labels[:5]) == {0}
    # the first pick is the frame nearest the mean; the order is the same every time
    assert order[0] == int(np.argmin(((x - x.mean(axis=0)) ** 2).sum(axis=1)))
    assert farthest_point_order(x) == order
    assert farthest_point_order(np.zeros((0, 4))) == []


def _covering(shapes, chosen) -> float:
    """The largest distance from any frame's aligned shape to its nearest chosen frame's."""
    d = np.sqrt(((shapes[:, None] - shapes[chosen][None]) ** 2).sum(axis=(2, 3)))
    return float(d.min(axis=1).max())


@grid
def test_chosen_frames_cover_the_shapes_of_grid_better_than_the_first_or_evenly_spaced():
    """The real property behind the order: the first N frames chosen leave no frame's shape
    (the corpus landmarks, Procrustes-aligned) as far from a chosen one as the first N
    frames in time do, or N evenly spaced frames. Measured on 6 clips (150 candidates),
    the worst-covered frame's distance: N=5 0.064 (first 0.078, even 0.073); N=10 0.047
    (0.060, 0.052); N=20 0.040 (0.058, 0.043)."""
    corpus = open_corpus(GRID_ROOT, clips=6)
    videos = find_videos([c.video for c in corpus.clips])
    candidates, order, facts = choose_candidates(videos, progress=False)
    again = choose_candidates(videos, progress=False)
    assert again[1] == order and again[0] == candidates          # deterministic
    assert len(candidates) == 150 and sorted(facts) == [c.name for c in corpus.clips]
    truth = {c.name: read_landmarks(c) for c in corpus.clips}
    shapes = np.array([truth[c.clip][c.frame] for c in candidates], np.float64)
    ok = np.isfinite(shapes).all(axis=(1, 2))
    assert ok.all()
    _, aligned, _ = generalised_procrustes(shapes)
    n = len(candidates)
    for m in (5, 10, 20):
        assert order[:m] != list(range(m))
        chosen = _covering(aligned, order[:m])
        first = _covering(aligned, list(range(m)))
        even = _covering(aligned, list(np.linspace(0, n - 1, m).round().astype(int)))
        assert chosen < first, (m, chosen, first)
        if m <= 10:
            assert chosen < even, (m, chosen, even)


def test_candidates_on_the_synthetic_talker(synthetic_root):
    videos = find_videos([synthetic_root])
    candidates, order, facts = choose_candidates(videos, progress=False)
    # 4 clips of 30 frames: every third frame, from the first one
    assert len(candidates) == 40 and sorted(order) == list(range(40))
    assert [c.frame for c in candidates[:10]] == [1, 4, 7, 10, 13, 16, 19, 22, 25, 28]
    assert facts["syn000"] == {"frames": 30, "width": 160, "height": 128}
    assert sum(c.box is not None for c in candidates) >= 36      # the detector finds the face
    # frames without a face found come last
    found = [candidates[i].box is not None for i in order]
    assert found == sorted(found, reverse=True)
    assert order[:8] != list(range(8))
    assert len({candidates[i].clip for i in order[:4]}) >= 3       # spread over the clips
    # at most max_frames candidates
    few, few_order, _ = choose_candidates(videos, max_frames=10, progress=False)
    assert len(few) <= 10 and sorted(few_order) == list(range(len(few)))


def test_find_videos(tmp_path, synthetic_root):
    folder = tmp_path / "talker"
    folder.mkdir()
    (folder / "README.md").write_text("not a video")
    (folder / ".hidden.mpg").write_bytes(b"")
    src = synthetic_root / "video" / "syn000.mkv"
    (folder / "a.mkv").symlink_to(src)
    (folder / "b.MKV").symlink_to(src)
    assert [v.clip for v in find_videos([folder])] == ["a", "b"]
    # a corpus folder: its video/
    assert [v.clip for v in find_videos([synthetic_root])] == ["syn000", "syn001", "syn002", "syn003"]
    # a file as given, and the same file twice is one clip
    assert [v.clip for v in find_videos([src, src])] == ["syn000"]
    with pytest.raises(CorpusError, match="no such video"):
        find_videos([tmp_path / "missing.mpg"])
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(CorpusError, match="no videos"):
        find_videos([empty])
    other = tmp_path / "other"
    other.mkdir()
    (other / "a.mkv").symlink_to(synthetic_root / "video" / "syn001.mkv")
    with pytest.raises(CorpusError, match="clip name 'a' is taken twice"):
        find_videos([folder, other])
    spaced = tmp_path / "my video.mkv"
    spaced.symlink_to(src)
    with pytest.raises(CorpusError, match="without spaces"):
        find_videos([spaced])


# ---------------------------------------------------------------- the template

def test_template_is_a_symmetric_unit_mean_face():
    assert TEMPLATE.shape == (68, 2)
    assert np.allclose(TEMPLATE.mean(axis=0), 0, atol=1e-4)
    assert np.linalg.norm(TEMPLATE) == pytest.approx(1, abs=1e-3)
    assert np.allclose(TEMPLATE[MIRROR] * [-1, 1], TEMPLATE, atol=1e-4)
    assert sorted(MIRROR) == list(range(68)) and (MIRROR[MIRROR] == np.arange(68)).all()
    assert TEMPLATE[36, 1] == pytest.approx(TEMPLATE[45, 1])          # eyes level
    assert TEMPLATE[8, 1] > TEMPLATE[57, 1] > TEMPLATE[33, 1] > TEMPLATE[30, 1] > TEMPLATE[27, 1]
    assert TEMPLATE[36, 0] < TEMPLATE[39, 0] < 0 < TEMPLATE[42, 0] < TEMPLATE[45, 0]
    # placed in a box: scaled by its width, moved with it
    a = template_in_box((10, 20, 100, 100))
    b = template_in_box((30, 20, 200, 200))
    assert np.linalg.norm(a[45] - a[36]) * 2 == pytest.approx(np.linalg.norm(b[45] - b[36]))


@grid
def test_template_in_the_detected_box_is_near_grid_landmarks():
    """The start before any model: on the first chosen frames of 3 GRID clips, within 0.06
    nme of the corpus landmarks (measured median 0.04)."""
    corpus = open_corpus(GRID_ROOT, clips=3)
    videos = find_videos([c.video for c in corpus.clips])
    candidates, _, _ = choose_candidates(videos, max_frames=30, progress=False)
    truth = {c.name: read_landmarks(c) for c in corpus.clips}
    errors = [nme(template_in_box(c.box), truth[c.clip][c.frame]) for c in candidates]
    assert np.median(errors) < 0.06 and max(errors) < 0.1


# ---------------------------------------------------------------- the session

@pytest.fixture()
def synthetic_labelling(tmp_path, synthetic_root):
    made = []

    def make(folder=None, **options):
        lab = open_session([synthetic_root], folder or tmp_path / "labels", progress=False, **options)
        made.append(lab)
        return lab

    yield make
    for lab in made:
        lab.predictor.stop()


def _truth(synthetic_root):
    corpus = open_corpus(synthetic_root)
    return {c.name: read_landmarks(c).astype(np.float64) for c in corpus.clips}


def test_session_resumes_with_states_points_and_labels(synthetic_labelling, tmp_path, synthetic_root):
    truth = _truth(synthetic_root)
    lab = synthetic_labelling(k=100)          # no model: this test is about the state
    s = lab.session
    first, second, third, fourth = s.order[:4]
    assert s.current == first
    points = {}
    for i in (second, first):                      # done in this order
        c = s.candidates[i]
        points[(c.clip, c.frame)] = truth[c.clip][c.frame] + 0.25
        s.set_frame(i, "done", points[(c.clip, c.frame)])
    s.set_frame(third, "skip", None)
    draft = template_points(s, fourth) + 1.5
    s.set_frame(fourth, "draft", draft)
    s.set_current(fourth)
    lab.predictor.stop()

    again = synthetic_labelling()
    r = again.session
    assert r.order == s.order and r.candidates == s.candidates and r.current == fourth
    assert [r.state_of(i).state for i in s.order[:5]] == ["done", "done", "skip", "draft", "todo"]
    assert np.allclose(r.state_of(fourth).points, draft, atol=1e-3)
    labels = read_labels(tmp_path / "labels")
    assert list(labels) == list(points)            # labelled.txt in the order done
    for key, p in points.items():
        assert np.allclose(labels[key], p, atol=1e-3)
    # a frame no longer done leaves labelled.txt
    r.set_frame(first, "draft", None)
    assert list(read_labels(tmp_path / "labels")) == [k for k in points if k != (
        s.candidates[first].clip, s.candidates[first].frame)]


def test_labelled_txt_decides_what_is_done(synthetic_labelling, tmp_path, synthetic_root):
    lab = synthetic_labelling(k=100)
    s = lab.session
    i = s.order[0]
    s.set_frame(i, "done", template_points(s, i))
    lab.predictor.stop()
    # labelled.txt written elsewhere: one frame that was never chosen, and not the one done
    (tmp_path / "labels" / "labelled.txt").write_text("syn002 2\n")
    pts = tmp_path / "labels" / "pts" / "syn002"
    pts.mkdir(parents=True, exist_ok=True)
    (pts / "2.pts").write_text("version: 1\nn_points: 68\n{\n" + "10 20\n" * 68 + "}\n")
    r = synthetic_labelling().session
    assert r.state_of(i).state == "draft"
    added = [j for j, c in enumerate(r.candidates) if (c.clip, c.frame) == ("syn002", 2)]
    assert len(added) == 1 and r.state_of(added[0]).state == "done"
    assert np.allclose(r.state_of(added[0]).points, [9, 19])        # .pts count from 1
    assert (tmp_path / "labels" / "frames" / "syn002" / "2.jpg").is_file()


def test_session_errors_name_the_file(synthetic_labelling, tmp_path, synthetic_root):
    lab = synthetic_labelling(k=100)
    lab.predictor.stop()
    folder = tmp_path / "labels"
    # other videos than the session's
    with pytest.raises(CorpusError, match="other videos.*not given now: syn001"):
        open_session([synthetic_root / "video" / "syn000.mkv"], folder, progress=False)
    # labels of a clip not given
    (folder / "labelled.txt").write_text("elsewhere 3\n")
    (folder / "pts" / "elsewhere").mkdir(parents=True)
    (folder / "pts" / "elsewhere" / "3.pts").write_text(
        "version: 1\nn_points: 68\n{\n" + "10 20\n" * 68 + "}\n")
    with pytest.raises(CorpusError, match="lists clip 'elsewhere'"):
        open_session([synthetic_root], folder, progress=False)
    (folder / "labelled.txt").write_text("")
    # a broken session file
    session = folder / SESSION_NAME
    session.write_text("{not json")
    with pytest.raises(CorpusError, match=f"{SESSION_NAME}: not JSON"):
        open_session([synthetic_root], folder, progress=False)
    data = {"format": "facecast-label-session", "version": 1, "clips": {}}
    session.write_text(json.dumps(data))
    with pytest.raises(CorpusError, match="other videos|malformed"):
        open_session([synthetic_root], folder, progress=False)


def test_cli_errors_are_one_line(tmp_path, capsys):
    code, _, err = run_cli(["label", tmp_path / "missing.mpg", "--port", "0", "-o", tmp_path / "l"],
                           capsys)
    assert code == 2 and err.strip().startswith("facecast: error:") and "missing.mpg" in err
    assert len(err.strip().splitlines()) == 1
    code, _, err = run_cli(["label", tmp_path, "--port", "0", "--frames", "0"], capsys)
    assert code == 2 and "--frames" in err


# ---------------------------------------------------------------- predictions

def test_predictions_after_k_frames_beat_the_template(synthetic_labelling, synthetic_root):
    """A model of the first 5 frames done (exact landmarks + 0.3 px noise) predicts the
    next frames of the synthetic talker to 0.004-0.008 nme (the template in the box:
    0.13-0.19); asserted: below 0.03 and below a fifth of the template's."""
    truth = _truth(synthetic_root)
    lab = synthetic_labelling()
    s, p = lab.session, lab.predictor
    rng = np.random.default_rng(0)
    assert p.k == 5
    for n, i in enumerate(s.order[:8]):
        c = s.candidates[i]
        real = truth[c.clip][c.frame]
        if n < p.k:
            p.want(i)
            assert p.wait_idle(60) and p.prediction(i) is None and not p.pending(i)
        else:
            p.want(i)
            assert p.wait_idle(120)
            got = p.prediction(i)
            assert got is not None and got.model_frames == n
            template = nme(template_points(s, i), real)
            assert nme(got.points, real) < min(0.03, template / 5), (n, nme(got.points, real), template)
        s.set_frame(i, "done", real + rng.normal(0, 0.3, (68, 2)))
        p.changed()
    status = p.status()
    assert status["error"] is None and status["builds"] >= 2


# ---------------------------------------------------------------- HTTP

@pytest.fixture(scope="module")
def served(tmp_path_factory, synthetic_root):
    lab = open_session([synthetic_root], tmp_path_factory.mktemp("label-http") / "labels",
                       progress=False, k=100)
    server, _ = serve_in_thread(lab, 0)
    yield lab, server.server_port
    server.shutdown()
    server.server_close()
    lab.predictor.stop()


def _call(port, path, body=None, raw: bytes | None = None, method=None):
    data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
    req = urllib.request.Request(f"http://127.0.0.1:{port}{path}", data=data, method=method,
                                 headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            payload = r.read()
            return r.status, (json.loads(payload) if r.headers["Content-Type"] == "application/json"
                              else payload)
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def _raw(port: int, data: bytes, timeout: float = 5.0) -> int | None:
    """Send ``data`` on a fresh connection; the status of the reply (None if closed)."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=timeout)
    reply = b""
    try:
        sock.sendall(data)
        while True:
            chunk = sock.recv(65536)
            if not chunk:
                break
            reply += chunk
    except (TimeoutError, ConnectionResetError):
        pass
    finally:
        sock.close()
    return int(reply.split(b" ", 2)[1]) if reply.startswith(b"HTTP/") else None


def _still_serving(port):
    status, summary = _call(port, "/api/session")
    assert status == 200 and summary["counts"]["total"] == 40


def test_the_page_and_a_frame_are_served(served):
    lab, port = served
    status, page = _call(port, "/")
    assert status == 200 and b"label.js" in page
    for name in ("label.js", "label.css"):
        assert _call(port, f"/static/{name}")[0] == 200
    status, summary = _call(port, "/api/session")
    assert [f["id"] for f in summary["frames"]] == lab.session.order
    assert summary["current"] == lab.session.current and summary["k"] == 100
    assert [g["name"] for g in summary["groups"]][:2] == ["jaw", "right brow"]
    i = summary["current"]
    status, frame = _call(port, f"/api/frames/{i}")
    assert status == 200 and frame["source"] == "template" and not frame["pending"]
    assert (frame["width"], frame["height"]) == (160, 128) and len(frame["points"]) == 68
    status, jpeg = _call(port, f"/api/frames/{i}/image")
    assert status == 200 and jpeg[:2] == b"\xff\xd8"


def test_a_frame_is_saved_and_read_back(served):
    lab, port = served
    i = lab.session.order[1]
    points = (np.array(_call(port, f"/api/frames/{i}")[1]["points"]) + 2.0).tolist()
    status, reply = _call(port, f"/api/frames/{i}", {"state": "done", "points": points})
    assert status == 200 and reply["frame"]["state"] == "done" and reply["frame"]["source"] == "saved"
    assert reply["counts"]["done"] == 1 and reply["next"] != i
    assert np.allclose(_call(port, f"/api/frames/{i}")[1]["points"], points, atol=1e-3)
    c = lab.session.candidates[i]
    assert np.allclose(read_labels(lab.session.folder)[(c.clip, c.frame)], points, atol=1e-3)
    assert _call(port, "/api/current", {"id": i}) == (200, {"current": i})
    assert lab.session.current == i
    # skip, and back to do
    assert _call(port, f"/api/frames/{i}", {"state": "skip"})[1]["frame"]["state"] == "skip"
    assert read_labels(lab.session.folder) == {}
    assert _call(port, f"/api/frames/{i}", {"state": "todo"})[1]["frame"]["state"] == "todo"


@pytest.mark.parametrize("path, body, status, field", [
    ("/api/frames/0", {"state": "done", "points": [[1, 2]] * 67}, 400, "points"),
    ("/api/frames/0", {"state": "done", "points": [[1, 2, 3]] * 68}, 400, "points"),
    ("/api/frames/0", {"state": "done", "points": [["1", 2]] * 68}, 400, "points"),
    ("/api/frames/0", {"state": "done", "points": [[True, 2]] * 68}, 400, "points"),
    ("/api/frames/0", {"state": "done", "points": [[1e9, 2]] * 68}, 400, "points"),
    ("/api/frames/0", {"state": "done", "points": "everywhere"}, 400, "points"),
    ("/api/frames/0", {"state": "finished"}, 400, "state"),
    ("/api/frames/0", {"points": [[1, 2]] * 68}, 400, "state"),
    ("/api/frames/0", {"state": "done"}, 400, "points"),
    ("/api/frames/40", {"state": "skip"}, 404, "id"),
    ("/api/frames/99999", {"state": "skip"}, 404, "id"),
    ("/api/current", {"id": "3"}, 400, "id"),
    ("/api/current", {"id": 40}, 404, "id"),
    ("/api/current", {"id": -1}, 404, "id"),
    ("/api/current", {"id": 2 ** 80}, 404, "id"),
])
def test_bad_fields_are_refused_naming_them(served, capfd, path, body, status, field):
    _, port = served
    got, reply = _call(port, path, body)
    assert got == status and reply.get("field") == field, reply
    _still_serving(port)
    assert "Traceback" not in capfd.readouterr().err


@pytest.mark.parametrize("path", ["/api/frames/-1", "/api/frames/abc", "/api/frames/1/../../x",
                                  "/api/frames/12345678901234", "/api/frames/1/image/x",
                                  "/static/../label.py", "/static/label.py", "/nothing"])
def test_unknown_paths_are_404(served, path):
    _, port = served
    assert _raw(port, f"GET {path} HTTP/1.1\r\nHost: x\r\n\r\n".encode()) == 404
    _still_serving(port)


def test_hostile_bodies_are_refused_and_the_server_keeps_serving(served, capfd, monkeypatch):
    _, port = served
    post = "POST /api/frames/0 HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
    big = label_module.MAX_BODY_BYTES + 1
    cases = [
        (post + "Content-Length: 9\r\n\r\n{not json", 400),
        (post + "Content-Length: 2\r\n\r\n[]", 400),
        (post + "Content-Length: 3\r\n\r\nNaN", 400),
        (post + "\r\n{}", 411),                                  # no Content-Length
        (post + "Transfer-Encoding: chunked\r\n\r\n2\r\n{}\r\n0\r\n\r\n", 411),
        (post + "Content-Length: -1\r\n\r\n{}", 400),
        (post + "Content-Length: 2\r\nContent-Length: 3\r\n\r\n{}", 400),
        (post + f"Content-Length: {big}\r\n\r\n" + "x" * 100, 413),
        (post + "Content-Length: 99999999999999999999999\r\n\r\n{}", 413),
        (post + f"Content-Length: {2 * 40 + 2}\r\n\r\n" + "[" * 40 + "]" * 40 + "{}", 400),
        ("BREW /api/session HTTP/1.1\r\n\r\n", 501),
        ("garbage\r\n\r\n", 400),
    ]
    for request, status in cases:
        assert _raw(port, request.encode()) == status, request[:80]
        _still_serving(port)
    # a body that never arrives is answered (408) at the deadline, not waited on forever
    monkeypatch.setattr(label_module.Handler, "request_timeout", 0.5)
    monkeypatch.setattr(label_module.Handler, "request_deadline", 1.0)
    t0 = time.monotonic()
    assert _raw(port, (post + "Content-Length: 100\r\n\r\n{").encode(), timeout=10) == 408
    assert time.monotonic() - t0 < 5
    _still_serving(port)
    # an exception in a handler is a 500 and one line, never a traceback
    monkeypatch.setattr(label_module.Labelling, "summary", lambda self: 1 / 0)
    assert _call(port, "/api/session")[0] == 500
    monkeypatch.undo()
    _still_serving(port)
    err = capfd.readouterr().err
    assert "Traceback" not in err and "ZeroDivisionError" in err


def test_only_loopback(served):
    lab, _ = served
    with pytest.raises(label_module.LabelError, match="loopback"):
        label_module.make_server(lab, 0, host="0.0.0.0")


def test_package_ships_the_page():
    from importlib import resources
    folder = resources.files("facecast.enrol").joinpath("static")
    assert sorted(p.name for p in folder.iterdir() if not p.name.startswith(".")) == \
        ["label.css", "label.html", "label.js"]
    assert Path(label_module.__file__).parent.joinpath("static", "label.js").is_file()
