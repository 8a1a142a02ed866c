"""The perceptual test's parts: measures, test movies, the answer store, the server's API,
the report and the objective observer (the browser session is test_perceptual_browser.py)."""

from __future__ import annotations

import csv
import json
import sqlite3
import threading
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from facecast.cli.main import main
from facecast.model.build import build_model
from facecast.perceptual import store
from facecast.perceptual.measures import MEASURES, Masks, as_score, distances, ssim_map
from facecast.perceptual.media import write_strip
from facecast.perceptual.movies import (MovieSpec, PerceptualError, codec_params, degraded,
                                        load_view, make_test_movie, parse_tests, project_view,
                                        variance_share)
from facecast.perceptual.objective import match_level
from facecast.perceptual.report import run_report
from facecast.perceptual.server import make_server


# ---------------------------------------------------------------- measures

def _masks(n, h, w):
    face = np.zeros((n, h, w), bool)
    face[:, 2:-2, 2:-2] = True
    mouth = np.zeros_like(face)
    mouth[:, h // 2:h // 2 + 3, 4:8] = True
    return Masks.of(face, mouth)


def test_identical_movies_are_at_distance_zero():
    rng = np.random.default_rng(1)
    movie = rng.integers(0, 256, (3, 20, 16, 3), dtype=np.uint8)
    d = distances(movie, movie.copy(), _masks(3, 20, 16))
    assert d == {"psnr": 0.0, "ssim": pytest.approx(0.0, abs=1e-6), "mouth_psnr": 0.0}
    assert np.allclose(ssim_map(movie[0], movie[0]), 1.0, atol=1e-5)


def test_a_constant_offset_has_its_known_mse_and_mouth_weights_sum_to_one():
    a = np.full((2, 20, 16, 3), 100, np.uint8)
    masks = _masks(2, 20, 16)
    d = distances(a, a + 4, masks)
    assert d["psnr"] == pytest.approx(16.0) and d["mouth_psnr"] == pytest.approx(16.0)
    assert as_score("psnr", d["psnr"]) == pytest.approx(10 * np.log10(255 ** 2 / 16))
    assert np.allclose(masks.weights.sum(axis=(1, 2)), 1.0)
    # an error only in the mouth counts nine times more in the mouth-weighted measure
    mouth = masks.weights > masks.weights[masks.face].min() * 1.5
    c = a.copy()
    c[mouth] += 10
    d = distances(a, c, masks)
    share = mouth[0].sum() / masks.face[0].sum()
    assert d["mouth_psnr"] / d["psnr"] == pytest.approx(0.5 / share)


def test_matching_on_a_ladder_known_answers():
    levels = np.linspace(0, 1, 5)
    ladder = np.array([0, 1, 2, 3, 4.0])
    assert match_level(levels, ladder, 2.5) == (pytest.approx(0.625), False)
    assert match_level(levels, ladder, 0.0) == (0.0, False)
    assert match_level(levels, ladder, 9.0) == (1.0, True)
    # a ladder that steps back is read through its running maximum
    assert match_level(levels, np.array([0, 2, 1.5, 3, 4.0]), 1.8)[0] == pytest.approx(0.225)


# ---------------------------------------------------------------- test movies

def test_movie_specs_parse_and_refuse_with_the_name():
    assert MovieSpec.parse("t6") == MovieSpec("t6", "t", 6)
    assert MovieSpec.parse("kbps2.5").key == "kbps2.5"
    for bad in ("t0", "t1.5", "kbps0", "q3", ""):
        with pytest.raises(PerceptualError, match="test"):
            MovieSpec.parse(bad)


def test_a_test_the_model_cannot_make_is_refused(model):
    with pytest.raises(PerceptualError, match=f"t{model.t_combined + 1}"):
        parse_tests([f"t{model.t_combined + 1}"], model)


def test_truncating_c_is_the_model_with_that_many_parameters(full_model, train_corpus,
                                                             held_out_corpus):
    """The nested-PCA claim the test movies rest on: c[:t] of a big model == a t-model."""
    t = 4
    small = build_model(train_corpus, variance=1.0, sub_variance=1.0, count=t, progress=False)[0]
    view = load_view(held_out_corpus.clips[0], max_frames=6)
    spec = MovieSpec.parse(f"t{t}")
    big_movie, info = make_test_movie(full_model, view, spec)
    small_movie, _ = make_test_movie(small, view, spec)
    assert np.abs(big_movie.astype(int) - small_movie.astype(int)).max() <= 1
    assert info["variance_share"] == pytest.approx(variance_share(small, t))
    assert variance_share(full_model, full_model.t_combined) == pytest.approx(1.0)


def test_more_parameters_rebuild_the_clip_better(full_model, held_out_corpus):
    view = load_view(held_out_corpus.clips[0], max_frames=8)
    params = project_view(full_model, view)
    d = [distances(view.original, make_test_movie(full_model, view, MovieSpec.parse(f"t{t}"),
                                                  params)[0], view.masks)["psnr"]
         for t in (1, 3, full_model.t_combined)]
    assert d[0] > d[1] > d[2]


def test_codec_movies_keep_the_rate(full_model, held_out_corpus, tmp_path):
    from facecast.model.modelio import load_model, save_model

    save_model(full_model, tmp_path / "m.fcm")             # a stream names its model by its id
    model = load_model(tmp_path / "m.fcm")
    view = load_view(held_out_corpus.clips[0], max_frames=20)
    pose, c = project_view(model, view)
    out_pose, out_c, kbps = codec_params(model, pose, c, 4.0)
    assert out_pose.shape == pose.shape and out_c.shape == c.shape
    assert 0 < kbps <= 4.0 * 1.05
    assert np.linalg.norm(out_c - c) < 0.5 * np.linalg.norm(c)     # decoded, not zeros


# ---------------------------------------------------------------- store

def _new_db(path, keys=("t1", "t2", "t3")):
    conn = store.connect(path)
    store.init_study(conn, [{"key": k, "label": k, "kind": "t", "value": float(k[1:]),
                             "variance_share": 0.1} for k in keys], {"model_id": "m"})
    return conn


def test_a_participant_gets_every_test_three_times_in_random_order(tmp_path):
    conn = _new_db(tmp_path / "a.sqlite")
    made = store.new_participant(conn, "x", ["gaussian_blur"], ["c0", "c1", "c2"], 3, 5, seed=3)
    rows = conn.execute("SELECT test, repetition, clip, start_level FROM trials "
                        "ORDER BY position").fetchall()
    assert made["total"] == len(rows) == 9
    assert sorted((r[0], r[1]) for r in rows) == [(t, k) for t in ("t1", "t2", "t3") for k in range(3)]
    assert all(r[2] == f"c{r[1]}" for r in rows)                 # repetition r shows clip r
    assert {r[3] for r in rows} <= {0.0, 0.25, 0.5, 0.75, 1.0}
    assert store.progress(conn, made["id"])["answered"] == 0


def test_answers_are_kept_once_and_checked(tmp_path):
    conn = _new_db(tmp_path / "a.sqlite")
    pid = store.new_participant(conn, "x", ["g"], ["c"], 1, 5)["id"]
    first = store.progress(conn, pid)["next"]["position"]
    store.answer(conn, pid, first, 0.25, 3.0, 2)
    store.answer(conn, pid, first, 0.75)                         # a second press keeps the first
    assert store.answers(conn)[0]["level"] == 0.25
    assert store.progress(conn, pid)["answered"] == 1
    for bad, match in ((1.5, "level"), ("0.5", "level"), (None, "level")):
        with pytest.raises(store.StoreError, match=match):
            store.answer(conn, pid, 1, bad)
    with pytest.raises(store.StoreError, match="no such trial"):
        store.answer(conn, pid, 99, 0.5)
    with pytest.raises(store.StoreError, match="unknown"):
        store.answer(conn, "0" * 16, 0, 0.5)


def test_participants_spread_evenly_over_the_degradations(tmp_path):
    conn = _new_db(tmp_path / "a.sqlite")
    names = ["a", "b", "c", "d"]
    got = [store.new_participant(conn, "x", names, ["c"], 1, 3)["degradation"] for _ in range(8)]
    assert got == names + names


def test_a_database_of_another_study_is_refused(tmp_path):
    _new_db(tmp_path / "a.sqlite").close()
    with pytest.raises(store.StoreError, match="another --db"):
        _new_db(tmp_path / "a.sqlite", keys=("t1", "t9"))
    bad = tmp_path / "junk.sqlite"
    bad.write_bytes(b"not a database at all" * 100)
    with pytest.raises(store.StoreError, match="junk.sqlite"):
        store.connect(bad)


# ---------------------------------------------------------------- server

@pytest.fixture(scope="module")
def served(perceptual_study):
    study, port = perceptual_study
    return study, f"http://127.0.0.1:{port}"


def _call(url, body=None, raw=None):
    data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
    req = urllib.request.Request(url, data=data, headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def test_the_page_script_and_movies_are_served(served):
    study, url = served
    status, page = _call(url + "/")
    assert status == 200 and b"Match" in page and b"/static/app.js" in page
    assert _call(url + "/static/app.js")[0] == 200
    name = study.catalogue["tests"]["t1"][study.catalogue["clips"][0]]["file"]
    status, jpeg = _call(url + "/media/" + name)
    assert status == 200 and jpeg[:2] == b"\xff\xd8"
    for bad in ("/media/../answers.sqlite", "/media/%2e%2e%2fanswers.sqlite", "/static/../store.py",
                "/nothing"):
        assert _call(url + bad)[0] == 404


def test_several_participants_answer_at_once(served):
    study, url = served
    errors, ids = [], []

    def participant(k):
        try:
            status, body = _call(url + "/api/participants", {"name": f"p{k}"})
            pid = json.loads(body)["id"]
            ids.append(pid)
            state = json.loads(_call(f"{url}/api/participants/{pid}/next")[1])
            while not state["done"]:
                trial = state["trial"]
                assert "t1" not in json.dumps(trial) and "t2" not in json.dumps(trial)   # blind
                status, body = _call(f"{url}/api/participants/{pid}/answers",
                                     {"position": trial["position"], "level": 0.5, "seconds": 1.0})
                assert status == 200, body
                state = json.loads(body)
        except Exception as exc:       # collected: an assert in a thread would be lost
            errors.append(repr(exc))

    threads = [threading.Thread(target=participant, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert not errors
    conn = sqlite3.connect(study.db_path)
    counts = conn.execute("SELECT participant, COUNT(level) FROM trials GROUP BY participant").fetchall()
    conn.close()
    assert sorted(c for p, c in counts if p in ids) == [6] * 4


def test_bad_requests_get_a_clear_error(served):
    _, url = served
    status, body = _call(url + "/api/participants", raw=b"{not json")
    assert status == 400 and b"not JSON" in body
    status, body = _call(url + "/api/participants/" + "0" * 16 + "/next")
    assert status == 404 and b"unknown" in body
    pid = json.loads(_call(url + "/api/participants", {})[1])["id"]
    status, body = _call(f"{url}/api/participants/{pid}/answers", {"position": 0, "level": 7})
    assert status == 400 and b"level" in body
    status, body = _call(f"{url}/api/participants/{pid}/answers", {"position": "x", "level": 0.5})
    assert status == 400 and b"position" in body


def test_the_server_listens_on_loopback_only(served):
    study, _ = served
    with pytest.raises(PerceptualError, match="loopback"):
        make_server(study, 0, host="0.0.0.0")


# ---------------------------------------------------------------- report and objective

def test_the_report_gives_mean_and_standard_error(tmp_path):
    conn = _new_db(tmp_path / "a.sqlite", keys=("t1", "t2"))
    for levels in ((0.2, 0.4, 0.6, 0.1, 0.1, 0.1),):
        pid = store.new_participant(conn, "x", ["gaussian_blur"], ["c"], 3, 11, seed=0)["id"]
        rows = conn.execute("SELECT position, test FROM trials WHERE participant=? ORDER BY test, "
                            "position", (pid,)).fetchall()
        for (pos, _), lv in zip(rows, levels):
            store.answer(conn, pid, pos, lv)
    conn.close()
    result = run_report(tmp_path / "a.sqlite", tmp_path / "out")
    with open(result["csv"]) as f:
        report = {r["test"]: r for r in csv.DictReader(f)}
    assert float(report["t1"]["mean"]) == pytest.approx(0.4)
    assert float(report["t1"]["se"]) == pytest.approx(0.2 / np.sqrt(3))
    assert float(report["t2"]["se"]) == pytest.approx(0.0)
    assert Path(result["png"]).stat().st_size > 5000


def test_report_errors_name_the_database(tmp_path, capsys):
    assert main(["perceptual", "report", str(tmp_path / "none.sqlite"), "-o", str(tmp_path)]) == 2
    assert "none.sqlite" in capsys.readouterr().err
    _new_db(tmp_path / "empty.sqlite").close()
    assert main(["perceptual", "report", str(tmp_path / "empty.sqlite"), "-o", str(tmp_path)]) == 2
    assert "no answers" in capsys.readouterr().err


def test_the_observer_finds_a_degraded_original_at_its_own_level(held_out_corpus):
    """A 'test movie' that is the original blurred at 0.4 must match gaussian blur at 0.4."""
    view = load_view(held_out_corpus.clips[0], max_frames=10)
    levels = np.linspace(0, 1, 21)
    target = distances(view.original, degraded(view, "gaussian_blur", 0.4), view.masks)
    ladder = [distances(view.original, degraded(view, "gaussian_blur", lv), view.masks) for lv in levels]
    for m in MEASURES:
        level, beyond = match_level(levels, np.array([d[m] for d in ladder]), target[m])
        assert level == pytest.approx(0.4, abs=1e-6) and not beyond


def test_the_objective_command_writes_its_figure(full_model, synthetic_root, tmp_path):
    from facecast.model.modelio import save_model

    save_model(full_model, tmp_path / "m.fcm")
    out = tmp_path / "obj"
    assert main(["perceptual", "objective", str(tmp_path / "m.fcm"), str(synthetic_root), "-o",
                 str(out), "--tests", "t1,t3", "--levels", "5", "--frames", "8", "-q",
                 "--degradations", "gaussian_blur,temporal_blur"]) == 0
    with open(out / "objective.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 * 3 * 2                         # degradations x measures x tests
    by = {(r["degradation"], r["measure"], r["test"]): float(r["mean"]) for r in rows}
    # the 1-parameter movie is matched with at least as much degradation as the 3-parameter one
    for d in ("gaussian_blur", "temporal_blur"):
        for m in MEASURES:
            assert by[(d, m, "t1")] >= by[(d, m, "t3")]
    assert (out / "objective.png").stat().st_size > 10_000


def test_bad_arguments_are_one_line_errors(full_model, synthetic_root, tmp_path, capsys):
    from facecast.model.modelio import save_model

    save_model(full_model, tmp_path / "m.fcm")
    assert main(["perceptual", "objective", str(tmp_path / "m.fcm"), str(synthetic_root), "-o",
                 str(tmp_path / "o"), "--tests", "t1,x9"]) == 2
    assert "x9" in capsys.readouterr().err
    assert main(["perceptual", "objective", str(tmp_path / "m.fcm"), str(synthetic_root), "-o",
                 str(tmp_path / "o"), "--degradations", "sepia"]) == 2
    assert "sepia" in capsys.readouterr().err


def test_strips_hold_every_frame_in_order(tmp_path):
    import cv2
    frames = np.stack([np.full((6, 4, 3), 20 * k, np.uint8) for k in range(12)])
    entry = write_strip(tmp_path / "s.jpg", frames, cols=5)
    assert entry == {"file": "s.jpg", "w": 4, "h": 6, "cols": 5, "n": 12}
    sheet = cv2.imread(str(tmp_path / "s.jpg"))[:, :, ::-1]
    assert sheet.shape == (18, 20, 3)
    for k in range(12):
        r, c = divmod(k, 5)
        assert abs(int(sheet[r * 6 + 3, c * 4 + 2, 0]) - 20 * k) <= 3


def test_a_trial_the_server_has_not_rendered_is_a_clear_error(served):
    study, url = served
    conn = store.connect(study.db_path)
    pid = store.new_participant(conn, "x", ["morphological"], study.catalogue["clips"], 1, 3)["id"]
    conn.close()
    status, body = _call(f"{url}/api/participants/{pid}/next")
    assert status == 400 and b"morphological" in body and b"not rendered" in body
