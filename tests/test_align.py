"""Phone alignment (speech/hmm.py, align.py, audio.py, textgrid.py, lipcheck.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from facecast.corpus.reader import Corpus, Word, open_corpus, read_alignment
from facecast.errors import CorpusError
from facecast.speech import hmm
from facecast.speech.audio import HOP_SECONDS, deltas, mfcc
from facecast.speech.lipcheck import closure_hits
from facecast.speech.textgrid import Interval, read_phones, read_tiers, write_textgrid

GRID = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "grid-s1"


def test_viterbi_uses_every_state_in_order_and_finds_a_known_boundary():
    # Two states, frames 0-6 fit state 0, frames 7-11 fit state 1.
    ll = np.full((12, 2), -10.0)
    ll[:7, 0] = 0.0
    ll[7:, 1] = 0.0
    path, score = hmm.viterbi(ll, np.log(np.array([0.9, 0.9])))
    assert path.tolist() == [0] * 7 + [1] * 5
    assert np.isfinite(score)
    assert hmm.viterbi(ll[:1], np.zeros(2) - 0.1) == (None, -np.inf)


def test_forward_backward_posteriors_are_distributions_and_agree_with_viterbi():
    rng = np.random.default_rng(0)
    ll = rng.normal(size=(20, 4))
    ll[:5, 0] += 6
    ll[5:10, 1] += 6
    ll[10:15, 2] += 6
    ll[15:, 3] += 6
    gamma, stay, total = hmm.forward_backward(ll, np.log(np.full(4, 0.8)))
    assert np.allclose(gamma.sum(axis=1), 1.0)
    assert gamma[0, 0] == pytest.approx(1.0) and gamma[-1, -1] == pytest.approx(1.0)
    path, score = hmm.viterbi(ll, np.log(np.full(4, 0.8)))
    assert np.array_equal(gamma.argmax(axis=1), path)
    assert total >= score                                   # the sum over paths bounds the best
    assert stay.sum() == pytest.approx(20 - 4, abs=1e-6)     # T - S self-loops on every path


def _toy_segments(rng, n=40):
    """Words of phones A B (or B A) whose frames come from well-separated Gaussians."""
    centres = {"A": np.full(3, -3.0), "B": np.full(3, 3.0), "sil": np.zeros(3)}
    segs, truth = [], []
    for k in range(n):
        pron = ("A", "B") if k % 2 else ("B", "A")
        lengths = rng.integers(6, 20, size=2)
        feats = np.concatenate([centres[p] + 0.5 * rng.standard_normal((m, 3))
                                for p, m in zip(pron, lengths)]).astype(np.float32)
        segs.append(hmm.Segment(feats, [pron]))
        truth.append(int(lengths[0]))
    return segs, truth


@pytest.mark.parametrize("trainer", [hmm.train, hmm.train_baum_welch])
def test_training_from_a_flat_start_recovers_boundaries(trainer):
    rng = np.random.default_rng(3)
    segs, truth = _toy_segments(rng)
    models, history = trainer(["A", "B", "sil"], segs, 4, 2, 2)
    assert history[3] >= history[0]                       # single-Gaussian rounds improve
    errors = []
    for seg, first in zip(segs, truth):
        _pron, path, _ = hmm.align_segment(models, seg)
        boundary = int(np.argmax(path[:, 0] != path[0, 0]))
        errors.append(abs(boundary - first))
    assert max(errors) <= 1


def test_mfcc_frames_line_up_with_time_and_deltas_of_a_ramp_are_constant():
    rate = 16000
    t = np.arange(int(0.5 * rate)) / rate
    tone = np.where(t < 0.25, 0.0, np.sin(2 * np.pi * 440 * t)).astype(np.float32)
    f = mfcc(tone + 1e-3 * np.random.default_rng(0).standard_normal(len(t)).astype(np.float32), rate)
    assert f.shape == (1 + (len(t) - 1) // int(HOP_SECONDS * rate), 39)
    onset = int(0.25 / HOP_SECONDS)
    energy = f[:, 0]
    assert energy[onset + 5:].mean() > energy[:onset - 5].mean() + 1     # c0 rises at the onset
    ramp = np.outer(np.arange(20.0), [1.0, 2.0])
    assert np.allclose(deltas(ramp)[2:-2], [1.0, 2.0])


def test_textgrid_round_trip_and_the_corpus_reads_its_words(tmp_path):
    words = [Interval(0.0, 0.5, "sil"), Interval(0.5, 0.8, 'say "hi"'), Interval(0.8, 1.2, "now")]
    phones = [Interval(0.5, 0.6, "S"), Interval(0.6, 0.8, "EY"), Interval(0.9, 1.2, "N")]
    path = tmp_path / "x.TextGrid"
    write_textgrid(path, {"words": words, "phones": phones}, 1.5)
    tiers = read_tiers(path)
    assert tiers["words"] == words
    assert tiers["phones"] == phones                   # the 0.8-0.9 gap was an empty interval
    assert [w.word for w in read_alignment(path)] == ["sil", 'say "hi"', "now"]
    write_textgrid(path, {"words": words}, 1.5)
    with pytest.raises(CorpusError, match="phones"):
        read_phones(path)


def test_closure_check_known_answer():
    """A face whose inner lips meet at frame 10: a /b/ over frames 9-11 passes, one over 20-22 fails."""
    lms = np.zeros((40, 68, 2))
    gap = np.full(40, 6.0)
    gap[10] = 0.5
    lms[:, 66, 1] = gap
    words = [Word(0.0, 1.6, "bob")]
    hits = closure_hits([Interval(9 / 25, 11 / 25, "B"), Interval(20 / 25, 22 / 25, "B"),
                         Interval(0.0, 0.2, "AA")], words, lms)
    assert hits == [True, False]
    # give or take one frame: a phone ending one frame before the closure still passes
    assert closure_hits([Interval(0.2, 9 / 25, "M")], words, lms) == [True]
    assert closure_hits([Interval(0.2, 8 / 25, "M")], words, lms) == [False]


def test_closure_check_ignores_the_resting_mouth_beside_the_word():
    """Lips closed at rest in the silence right after a word are not its closure."""
    lms = np.zeros((40, 68, 2))
    gap = np.full(40, 6.0)
    gap[10] = 1.0                     # the /p/ of a word over frames 10-24
    gap[25:] = 0.5                    # then silence, the mouth at rest
    lms[:, 66, 1] = gap
    words = [Word(10 / 25, 25 / 25, "pea")]
    phones = [Interval(10 / 25, 12 / 25, "P")]
    assert closure_hits(phones, words, lms) == [True]
    assert closure_hits(phones, words, lms, grow_frames=2) == [False]


@pytest.mark.corpus
@pytest.mark.skipif(not (GRID / "video").is_dir(), reason=f"{GRID} not present")
def test_grid_alignment_writes_textgrids_inside_the_word_boundaries(tmp_path):
    from facecast.speech.align import align_corpus

    corpus = open_corpus(GRID, clips=6)
    result = align_corpus(corpus, tmp_path / "tg", cache=tmp_path / "cache", progress=False,
                          rounds=3, mix_rounds=0, n_mix=1)
    assert result["clips"] == 6
    for clip in corpus.clips:
        words = read_alignment(clip.alignment)
        phones = read_phones(tmp_path / "tg" / f"{clip.name}.TextGrid")
        for w in words:
            inside = [p for p in phones if w.start - 1e-6 <= p.start and p.end <= w.end + 1e-6]
            assert inside and inside[0].start == pytest.approx(w.start) \
                and inside[-1].end == pytest.approx(w.end)


def test_phone_hmms_round_trip_and_a_bad_file_is_named(tmp_path):
    rng = np.random.default_rng(5)
    segs, _truth = _toy_segments(rng)
    models, _ = hmm.train_baum_welch(["A", "B", "sil"], segs, 2, 1, 2)
    path = tmp_path / "hmm.npz"
    hmm.save_models(models, path)
    back = hmm.load_models(path)
    assert back.phones == models.phones
    for name in ("weights", "means", "variances", "log_stay"):
        assert np.array_equal(getattr(back, name), getattr(models, name))
    for seg in segs[:3]:                                   # the same alignment either way
        assert np.array_equal(hmm.align_segment(back, seg)[1], hmm.align_segment(models, seg)[1])
    good = dict(np.load(path, allow_pickle=False))
    for field, value, match in (("variances", -good["variances"], "'variances': not all positive"),
                                ("weights", good["weights"] * 2, "'weights'"),
                                ("means", good["means"][:, :2], "'means' has shape"),
                                ("format", np.array("other"), "'format'")):
        np.savez(tmp_path / "bad.npz", **{**good, field: value})
        with pytest.raises(hmm.HMMFileError, match=rf"bad\.npz: .*{match}"):
            hmm.load_models(tmp_path / "bad.npz")
    (tmp_path / "junk.npz").write_bytes(b"no zip here")
    with pytest.raises(hmm.HMMFileError, match="junk.npz: not a readable phone-HMM file"):
        hmm.load_models(tmp_path / "junk.npz")


@pytest.mark.corpus
@pytest.mark.skipif(not (GRID / "video").is_dir(), reason=f"{GRID} not present")
def test_new_sentences_align_with_the_hmms_of_the_talkers_corpus(tmp_path, capsys):
    """Saved HMMs align other clips exactly as the training run would have; a phone they
    never saw is an error naming the word, before anything is written."""
    from facecast.cli.main import main
    from facecast.speech.align import align_corpus

    corpus = open_corpus(GRID, clips=8)
    train = Corpus(corpus.root, corpus.clips[:6])
    new = Corpus(corpus.root, corpus.clips[6:])
    saved = tmp_path / "hmm.npz"
    align_corpus(train, tmp_path / "a", cache=tmp_path / "cache", progress=False, rounds=2,
                 mix_rounds=0, n_mix=1, save_models=saved)
    models = hmm.load_models(saved)
    result = align_corpus(new, tmp_path / "b", cache=tmp_path / "cache", progress=False,
                          models=models, models_from=str(saved))
    assert result["clips"] == 2 and result["hmm"] == str(saved)
    for clip in new.clips:
        assert read_phones(tmp_path / "b" / f"{clip.name}.TextGrid")
    # The CLI: --hmm with the even split is refused; an unseen phone is named.
    assert main(["align", str(GRID), "-o", str(tmp_path / "c"), "--method", "even-split",
                 "--hmm", str(saved)]) == 2
    assert "--hmm and --save-hmm go with an HMM method" in capsys.readouterr().err
    narrow = hmm.PhoneModels(["sil"], models.weights[:1], models.means[:1], models.variances[:1],
                             models.log_stay[:1])
    with pytest.raises(CorpusError, match="word 'bin' needs phone B, which the HMMs of x.npz"):
        align_corpus(new, tmp_path / "d", cache=tmp_path / "cache", progress=False,
                     models=narrow, models_from="x.npz")
    assert not (tmp_path / "d").exists()
