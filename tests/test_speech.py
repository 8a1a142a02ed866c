"""The speech front end and files: lexicon, timings, the inventory format, `facecast say`."""

from __future__ import annotations

import dataclasses
import json

import av
import numpy as np
import pytest

from facecast.cli.main import main
from facecast.model.modelio import save_model
from facecast.params import load_params
from facecast.speech.inventory import InventoryError, load_inventory, save_inventory, subset
from facecast.speech.lexicon import UnknownWordError, text_to_phones
from facecast.speech.synth import UnitIndex
from facecast.speech.timing import DurationModel, TimingError, targets_from_file, targets_from_text
from test_synth import make_inventory


def test_words_to_phones_and_the_unknown_word_error():
    assert text_to_phones("Bin blue at F 2 now.") == [
        ("bin", ("B", "IH", "N")), ("blue", ("B", "L", "UW")), ("at", ("AE", "T")),
        ("f", ("EH", "F")), ("two", ("T", "UW")), ("now", ("N", "AW"))]
    with pytest.raises(UnknownWordError, match="'qzxv'.*--spell-unknown"):
        text_to_phones("bin qzxv now")
    used = []
    got = text_to_phones("bin qzxv", spell_unknown=True, on_fallback=lambda w, p: used.append((w, p)))
    assert used == [("qzxv", got[1][1])] and got[1][1][:3] == ("K", "Y", "UW")


def test_durations_come_from_context_and_scale_with_rate():
    inv = make_inventory()
    model = DurationModel(inv)
    tri = (str(inv.left[3]), str(inv.phone[3]), str(inv.right[3]))
    same = (inv.left == tri[0]) & (inv.phone == tri[1]) & (inv.right == tri[2])
    assert model.predict(*tri) == pytest.approx(inv.duration[same].mean())
    slow = targets_from_text("bin", model, rate=1.0)
    fast = targets_from_text("bin", model, rate=2.0)
    assert [t.label for t in slow] == ["sil", "B", "IH", "N", "sil"]
    d_slow = np.array([t.end - t.start for t in slow[1:-1]])
    d_fast = np.array([t.end - t.start for t in fast[1:-1]])
    assert np.allclose(d_fast, d_slow / 2)
    with pytest.raises(TimingError, match="rate"):
        targets_from_text("bin", model, rate=0)


def test_timing_files(tmp_path):
    model = DurationModel(make_inventory())
    p = tmp_path / "t.json"
    p.write_text(json.dumps({"phones": [{"phone": "B", "start": 0.2, "end": 0.3},
                                        {"phone": "IH1", "start": 0.3, "end": 0.45}]}))
    got = targets_from_file(p, model)
    assert [(t.label, t.start, t.end) for t in got][:3] == [("sil", 0.0, 0.2), ("B", 0.2, 0.3),
                                                           ("IH", 0.3, 0.45)]
    assert got[-1].label == "sil"
    p.write_text(json.dumps({"words": [{"word": "bin", "start": 0.1, "end": 0.4}]}))
    got = targets_from_file(p, model)
    assert [t.label for t in got] == ["sil", "B", "IH", "N", "sil"]
    assert got[1].start == 0.1 and got[3].end == pytest.approx(0.4)
    for bad, match in [({"phones": [{"phone": "B", "start": 0.3, "end": 0.2}]}, r"phones\[0\]|start < end"),
                       ({"phones": [{"phone": "QQ", "start": 0, "end": 0.2}]}, "unknown phone 'QQ'"),
                       ({"words": [{"word": "qzxv", "start": 0, "end": 0.2}]}, "qzxv"),
                       ({"phones": [{"phone": "B", "start": 0, "end": 0.2},
                                    {"phone": "B", "start": 0.1, "end": 0.3}]}, "before the previous"),
                       ([1, 2], "JSON object")]:
        p.write_text(json.dumps(bad))
        with pytest.raises(TimingError, match=match):
            targets_from_file(p, model)
    with pytest.raises(TimingError, match="not found"):
        targets_from_file(tmp_path / "none.json", model)


def test_inventory_round_trip_and_subset(tmp_path):
    inv = make_inventory()
    path = tmp_path / "inv.npz"
    save_inventory(inv, path)
    back = load_inventory(path)
    for f in dataclasses.fields(inv):
        a, b = getattr(inv, f.name), getattr(back, f.name)
        if isinstance(a, np.ndarray):
            assert np.array_equal(a, b), f.name
        else:
            assert a == b, f.name
    part = subset(inv, [2, 0])
    assert part.clips.tolist() == ["clip2", "clip0"]
    assert np.array_equal(part.clip_frames(0)[0], inv.clip_frames(2)[0])
    assert np.array_equal(UnitIndex.of(part).rest[1], UnitIndex.of(inv).rest[0])


@pytest.mark.parametrize("field, value, match", [
    ("format", np.array("something-else"), "format"),
    ("version", np.array(99), "version"),
    ("c", np.zeros((3, 6)), "c: expected"),
    ("pose", np.full((1, 4), np.nan), "pose"),
    ("phone", np.array([1, 2]), "phone"),
    ("clip", None, "clip"),
    ("start", None, "no field 'start'"),
    ("background", np.zeros((4, 4), np.uint8), "background"),
    ("meta", np.array("[1]"), "meta"),
])
def test_inventory_reader_names_the_bad_field(tmp_path, field, value, match):
    inv = make_inventory()
    good = tmp_path / "good.npz"
    save_inventory(inv, good)
    with np.load(good) as z:
        arrays = {k: z[k] for k in z.files}
    if field == "clip":
        arrays["clip"] = arrays["clip"][::-1].copy()          # not in clip order
    elif value is None:
        del arrays[field]
    else:
        arrays[field] = value
    bad = tmp_path / "bad.npz"
    with open(bad, "wb") as f:
        np.savez(f, **arrays)
    with pytest.raises(InventoryError, match=match) as info:
        load_inventory(bad)
    assert str(bad) in str(info.value)


def test_inventory_reader_refuses_pickles_and_garbage(tmp_path):
    bad = tmp_path / "obj.npz"
    with open(bad, "wb") as f:
        np.savez(f, format=np.array([{"a": 1}], dtype=object))
    with pytest.raises(InventoryError, match=str(bad)):
        load_inventory(bad)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip at all")
    with pytest.raises(InventoryError, match="not a readable inventory"):
        load_inventory(junk)


@pytest.fixture()
def model_and_inventory(tmp_path, model):
    """The synthetic talker's model with an inventory whose c fits it."""
    m_path, i_path = tmp_path / "m.fcm", tmp_path / "inv.npz"
    model_id = save_model(model, m_path)
    inv = make_inventory()
    rng = np.random.default_rng(0)
    c = np.zeros((len(inv.c), model.t_combined))
    c[:, :min(3, model.t_combined)] = 0.05 * rng.standard_normal((len(inv.c), 1)) \
        * np.sqrt(model.combined_variances[:min(3, model.t_combined)])
    inv = dataclasses.replace(inv, model_id=model_id, c=c,
                              background=np.full((120, 120, 3), 90, np.uint8),
                              background_pose=np.array([100.0, 0.0, 60.0, 60.0]))
    save_inventory(inv, i_path)
    return m_path, i_path


def test_say_writes_video_and_params(tmp_path, model_and_inventory, capsys):
    m_path, i_path = model_and_inventory
    out, params = tmp_path / "say.mp4", tmp_path / "say.npz"
    assert main([str(a) for a in ["say", m_path, i_path, "bin blue at two", "-o", out, "--params", params]]) == 0
    p = load_params(params).sequence
    with av.open(str(out)) as c:
        n = sum(1 for _ in c.decode(video=0))
    assert n == len(p.c) and p.rate == 25 and np.array_equal(p.pts, np.arange(n))
    assert "phones" in capsys.readouterr().err


def test_say_unknown_word_is_a_clear_error(tmp_path, model_and_inventory, capsys):
    m_path, i_path = model_and_inventory
    out = tmp_path / "x.mp4"
    assert main([str(a) for a in ["say", m_path, i_path, "bin qzxv", "-o", out]]) == 2
    err = capsys.readouterr().err
    assert err.startswith("facecast: error:") and "'qzxv'" in err and not out.exists()
    assert main([str(a) for a in ["say", m_path, i_path, "bin bttb", "-o", out, "--spell-unknown"]]) == 0
    assert "letter by letter" in capsys.readouterr().err


def _even_textgrids(corpus, folder, phones=("B", "IH", "N", "L", "UW")):
    """Made-up phone alignments for the synthetic talker: silence, five phones, silence."""
    from facecast.corpus.reader import read_landmarks
    from facecast.speech.textgrid import Interval, write_textgrid

    folder.mkdir()
    for clip in corpus.clips:
        n = len(read_landmarks(clip))
        end = n / 25.0
        edges = np.linspace(0.2, end - 0.2, len(phones) + 1)
        items = [Interval(0.0, 0.2, "sil")] + [Interval(float(edges[k]), float(edges[k + 1]), p)
                                               for k, p in enumerate(phones)] + [Interval(end - 0.2, end, "sil")]
        write_textgrid(folder / f"{clip.name}.TextGrid", {"phones": items}, end)


def test_eval_synth_json_has_every_figure_and_skips_inventory_clips(tmp_path, model, synthetic_corpus,
                                                                     train_corpus, capsys):
    from facecast.speech.inventory import build_inventory

    align = tmp_path / "align"
    _even_textgrids(synthetic_corpus, align)
    m_path = tmp_path / "m.fcm"
    save_model(model, m_path)
    from facecast.model.modelio import load_model
    loaded = load_model(m_path)
    inv = build_inventory(loaded, train_corpus, align, cache=None, progress=False)
    i_path = tmp_path / "inv.npz"
    save_inventory(inv, i_path)
    argv = ["eval", "synth", m_path, i_path, synthetic_corpus.root, "--json", "-q"]
    assert main([str(a) for a in argv]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["sentences"] == len(synthetic_corpus.clips) - len(train_corpus.clips)
    keys = {"corr", "rmse", "dtw", "mouth_nme", "psnr_db"}
    assert keys <= set(result) and 0 <= result["triphone_coverage"] <= 1
    for baseline in ("hard_concatenation", "context_free", "phone_mean"):
        assert keys <= set(result[baseline])
    # The inventory's own clips, with their own timings: every triphone is there.
    assert main([str(a) for a in argv + ["--include-inventory-clips"]]) == 0
    own = json.loads(capsys.readouterr().out)
    assert own["sentences"] == len(synthetic_corpus.clips)
    video = tmp_path / "sbs.mp4"
    assert main([str(a) for a in argv + ["--video", video, "--video-clips", 1, "--no-render"]]) == 0
    capsys.readouterr()
    with av.open(str(video)) as c:
        assert c.streams.video[0].codec_context.width == 2 * synthetic_corpus_width(synthetic_corpus)


def synthetic_corpus_width(corpus) -> int:
    from facecast.corpus.reader import iter_video
    return next(iter(iter_video(corpus.clips[0]))).shape[1]


def test_eval_synth_of_a_mouth_model_measures_the_mouth_in_the_full_scheme(tmp_path, train_corpus,
                                                                          synthetic_corpus, capsys):
    """A region model's rebuilt landmarks are measured at their corpus indices, and its
    side-by-side video draws the region into a still frame."""
    from facecast.model.build import build_model
    from facecast.model.pointsets import point_set
    from facecast.speech.inventory import build_inventory

    model = build_model(train_corpus, points=point_set("mouth"), centre=True, progress=False)[0]
    align = tmp_path / "align"
    _even_textgrids(synthetic_corpus, align)
    m_path, i_path = tmp_path / "m.fcm", tmp_path / "inv.npz"
    save_model(model, m_path)
    from facecast.model.modelio import load_model
    save_inventory(build_inventory(load_model(m_path), train_corpus, align, cache=None, progress=False),
                   i_path)
    video = tmp_path / "sbs.mp4"
    argv = ["eval", "synth", m_path, i_path, synthetic_corpus.root, "--json", "-q",
            "--video", video, "--video-clips", 1]
    assert main([str(a) for a in argv]) == 0
    result = json.loads(capsys.readouterr().out)
    for key in ("mouth_nme", "lip_corr", "mouth_psnr_db"):
        assert np.isfinite(result[key]) and np.isfinite(result["tracked"][key])
    # The clip's own parameters rebuild its mouth closely; synthesis from other clips less so.
    assert result["tracked"]["mouth_nme"] < 0.02 and result["tracked"]["mouth_nme"] <= result["mouth_nme"]
    with av.open(str(video)) as c:
        assert c.streams.video[0].codec_context.width == 2 * synthetic_corpus_width(synthetic_corpus)


def test_say_draws_a_mouth_model_over_a_whole_face_driven_by_the_same_units(tmp_path, train_corpus,
                                                                          synthetic_corpus, model, capsys):
    from facecast.model.build import build_model
    from facecast.model.modelio import load_model
    from facecast.model.pointsets import point_set
    from facecast.corpus.reader import Corpus, read_landmarks
    from facecast.speech.inventory import build_inventory

    align = tmp_path / "align"
    _even_textgrids(synthetic_corpus, align)
    mouth = build_model(train_corpus, points=point_set("mouth"), progress=False)[0]
    paths = {}
    for name, m in (("mouth", mouth), ("face", model)):
        paths[name] = (tmp_path / f"{name}.fcm", tmp_path / f"{name}-inv.npz")
        save_model(m, paths[name][0])
        save_inventory(build_inventory(load_model(paths[name][0]), train_corpus, align, cache=None,
                                       progress=False), paths[name][1])
    out = tmp_path / "say.mp4"
    argv = [*paths["mouth"], "bin blue", "-o", out, "--face", *paths["face"]]
    assert main([str(a) for a in ["say", *argv]]) == 0
    with av.open(str(out)) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) > 10
    # The face moves below the mouth region too: the jaw is the whole-face model's.
    chin = read_landmarks(train_corpus.clips[0])[0][8].astype(int)
    patch = np.array([f[chin[1] - 6:chin[1] + 6, chin[0] - 6:chin[0] + 6].astype(float) for f in frames])
    assert patch.std(axis=0).mean() > 2.0            # 4.1 here; 0.46 with the mouth over a still frame
    # Wrong order, or inventories of other units: clear errors, nothing written.
    bad = tmp_path / "bad.mp4"
    assert main([str(a) for a in ["say", *paths["face"], "bin", "-o", bad, "--face", *paths["mouth"]]]) == 2
    assert "--face draws a region model" in capsys.readouterr().err and not bad.exists()
    other = build_inventory(load_model(paths["face"][0]), Corpus(train_corpus.root, train_corpus.clips[:2]),
                            align, cache=None, progress=False)
    save_inventory(other, tmp_path / "other.npz")
    assert main([str(a) for a in ["say", *paths["mouth"], "bin", "-o", bad, "--face", paths["face"][0],
                                  tmp_path / "other.npz"]]) == 2
    assert "not the same units" in capsys.readouterr().err and not bad.exists()


def test_caches_follow_the_files_not_the_clip_names(tmp_path, model, synthetic_root, monkeypatch):
    """Another corpus's clip of the same name (GRID's talkers share sentence codes) is
    projected and its audio analysed afresh, not served from the first corpus's cache."""
    import shutil

    from facecast.corpus.reader import open_corpus
    from facecast.speech.align import corpus_features
    from facecast.speech.tracks import corpus_tracks

    other = tmp_path / "synthetic-corpus"          # the same folder name: the same MFCC cache file
    shutil.copytree(synthetic_root, other)
    first = open_corpus(synthetic_root, clips=1)
    name = first.clips[0].name
    lm_path = other / "landmarks" / f"{name}.npy"
    lms = np.load(lm_path)
    np.save(lm_path, lms + np.array([3.0, -2.0], dtype=lms.dtype))     # the face 3 px to the right
    shutil.copy(synthetic_root / "video" / sorted(p.name for p in (synthetic_root / "video").iterdir())[1],
                next((other / "video").glob(f"{name}.*")))            # another clip's picture and sound
    second = open_corpus(other, clips=1)
    cache = tmp_path / "cache"
    a = corpus_tracks(model, first, cache, progress=False)[name]
    b = corpus_tracks(model, second, cache, progress=False)[name]
    fresh = corpus_tracks(model, second, None, progress=False)[name]
    assert np.allclose(b.pose, fresh.pose) and np.allclose(b.c, fresh.c)
    assert not np.allclose(a.pose, b.pose)
    # The synthetic talker is silent: stand in for the MFCCs with the video's bytes.
    from facecast.speech import audio
    monkeypatch.setattr(audio, "clip_features",
                        lambda path: np.frombuffer(open(path, "rb").read()[-64:], np.uint8).astype(np.float32))
    fa = corpus_features(first, cache, progress=False)[name]
    fb = corpus_features(second, cache, progress=False)[name]
    assert np.array_equal(fb, corpus_features(second, None, progress=False)[name])
    assert fa.shape != fb.shape or not np.allclose(fa, fb)
