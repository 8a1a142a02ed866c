"""Phonetic segmentation of a corpus: forced alignment inside the word boundaries.

For every clip: the words of its alignment (GRID ``.align`` or a TextGrid),
their pronunciations from the CMU dictionary, MFCC features of its audio
(cached in ``out/speech/cache``), speaker-dependent phone HMMs trained on the
corpus itself (``hmm.train``: flat start, Viterbi re-estimation), and a Viterbi
alignment of each word's stretch of audio to its phones. Silences (``sil``,
``sp``) are one phone, ``sil``. One TextGrid per clip, tiers "words" and
"phones" (spec/textgrid.md).

``even_split`` is the baseline: each word's duration divided equally among its
phones.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from facecast.corpus.reader import Clip, Corpus, Word, read_alignment
from facecast.errors import CorpusError
from facecast.progress import track
from facecast.speech import audio, hmm
from facecast.speech.cache import is_current, read_cache, source_id, write_cache
from facecast.speech.lexicon import SILENCE, UnknownWordError, pronunciations
from facecast.speech.textgrid import Interval, write_textgrid

HOP = audio.HOP_SECONDS


@dataclass(frozen=True)
class ClipWords:
    clip: Clip
    words: list[Word]
    prons: list[list[tuple[str, ...]]]


def clip_words(clip: Clip) -> ClipWords:
    if clip.alignment is None:
        raise CorpusError(f"{clip.video}: no word alignment (align/{clip.name}.align) to align phones in")
    words = read_alignment(clip.alignment)
    if not words:
        raise CorpusError(f"{clip.alignment}: no words")
    prons = []
    for w in words:
        try:
            prons.append(pronunciations(w.word))
        except UnknownWordError as exc:
            raise CorpusError(f"{clip.alignment}: {exc}") from None
    return ClipWords(clip, words, prons)


def corpus_features(corpus: Corpus, cache: str | Path | None, progress: bool = True) -> dict[str, np.ndarray]:
    """MFCCs of every clip's audio, cached as one .npz per corpus folder name."""
    path = None if cache is None else Path(cache) / f"mfcc-{Path(corpus.root).resolve().name}.npz"
    stored = read_cache(path)
    sources = {c.name: source_id(c.video) for c in corpus.clips}
    todo = [c for c in corpus.clips
            if c.name not in stored or not is_current(stored, c.name, sources[c.name])]
    for clip in track(todo, "audio features", enabled=progress and bool(todo)):
        stored[clip.name] = audio.clip_features(clip.video)
        stored[f"{clip.name}.source"] = np.array(sources[clip.name])
    if todo:
        write_cache(path, stored)
    return {c.name: stored[c.name] for c in corpus.clips}


def _frames_of(word: Word, n: int) -> slice:
    """Feature frames whose centres fall in [start, end)."""
    a = int(np.ceil(word.start / HOP - 1e-9))
    b = int(np.ceil(word.end / HOP - 1e-9))
    return slice(min(max(a, 0), n), min(max(b, 0), n))


def segments_of(cw: ClipWords, feats: np.ndarray) -> list[tuple[Word, slice, hmm.Segment]]:
    out = []
    for w, prons in zip(cw.words, cw.prons):
        sl = _frames_of(w, len(feats))
        if sl.stop - sl.start >= 1:
            out.append((w, sl, hmm.Segment(feats[sl], prons)))
    return out


def even_split(words: list[Word], prons: list[list[tuple[str, ...]]]) -> list[Interval]:
    """The baseline segmentation: each word's time shared equally by its phones."""
    out = []
    for w, p in zip(words, prons):
        phones = p[0]
        edges = np.linspace(w.start, w.end, len(phones) + 1)
        out += [Interval(float(edges[i]), float(edges[i + 1]), ph) for i, ph in enumerate(phones)]
    return out


def viterbi_phones(models: hmm.PhoneModels, word: Word, sl: slice, seg: hmm.Segment) -> list[Interval]:
    """Phone intervals of one word from its Viterbi path (boundaries between frames)."""
    pron, path, _score = hmm.align_segment(models, seg)
    # Phone k's frames: the run of path entries with that phone position. Positions,
    # not phone ids, because a phone can repeat inside a word.
    pos = np.zeros(len(path), dtype=np.int64)
    if len(path) > 1:
        step = (path[1:, 1] < path[:-1, 1]) | (path[1:, 0] != path[:-1, 0])
        pos[1:] = np.cumsum(step)
    out = []
    t = word.start
    for k, phone in enumerate(pron):
        frames = np.nonzero(pos == k)[0]
        if len(frames) == 0:              # even-split fallback leaves none empty; be safe
            continue
        end = word.end if k == len(pron) - 1 else (sl.start + frames[-1] + 1) * HOP - HOP / 2
        end = float(min(max(end, t), word.end))
        out.append(Interval(float(t), end, phone))
        t = end
    return out


def phone_set(all_words: list[ClipWords]) -> list[str]:
    phones = {SILENCE}
    for cw in all_words:
        for prons in cw.prons:
            for p in prons:
                phones.update(p)
    return sorted(phones)


def train_models(corpus: Corpus, cache: str | Path | None = "out/speech/cache",
                 rounds: int = 6, mix_rounds: int = 4, n_mix: int = 2,
                 progress: bool = True, method: str = "baum-welch"):
    """(models, per-clip words, features, history) for ``corpus``."""
    words = [clip_words(c) for c in corpus.clips]
    feats = corpus_features(corpus, cache, progress)
    segments = [seg for cw in words for (_w, _sl, seg) in segments_of(cw, feats[cw.clip.name])]
    phones = phone_set(words)

    def report(r, n, score):
        if progress:
            print(f"HMM {method} round {r}/{n}: mean log-likelihood {score:.3f} per frame",
                  file=sys.stderr)

    if method == "baum-welch":
        models, history = hmm.train_baum_welch(phones, segments, rounds, mix_rounds, n_mix, report)
    elif method == "viterbi":
        models, history = hmm.train(phones, segments, rounds, mix_rounds, n_mix, report)
    else:
        raise ValueError(f"method: {method!r}, expected 'baum-welch' or 'viterbi'")
    return models, words, feats, history


def write_even_split(corpus: Corpus, out_dir: str | Path) -> dict:
    """The baseline segmentation as TextGrids: each word's time shared equally by its phones."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    n = 0
    for clip in corpus.clips:
        cw = clip_words(clip)
        phones = even_split(cw.words, cw.prons)
        n += len(phones)
        word_tier = [Interval(w.start, w.end, SILENCE if w.word in ("sil", "sp") else w.word)
                     for w in cw.words]
        write_textgrid(out_dir / f"{clip.name}.TextGrid", {"words": word_tier, "phones": phones},
                       cw.words[-1].end)
    return {"clips": len(corpus.clips), "phones": n, "method": "even split", "output": str(out_dir)}


def check_phones(models: hmm.PhoneModels, words: list[ClipWords], where: str) -> None:
    """CorpusError naming the first word with a phone the HMMs were not trained on."""
    known = set(models.phones)
    for cw in words:
        for w, prons in zip(cw.words, cw.prons):
            missing = sorted({p for pron in prons for p in pron} - known)
            if missing:
                raise CorpusError(f"{cw.clip.alignment or cw.clip.name}: word {w.word!r} needs phone "
                                  f"{missing[0]}, which the HMMs of {where} were not trained on")


def align_corpus(corpus: Corpus, out_dir: str | Path, cache: str | Path | None = "out/speech/cache",
                 progress: bool = True, models: hmm.PhoneModels | None = None,
                 models_from: str = "", save_models: str | Path | None = None,
                 **train_args) -> dict:
    """Align every clip of ``corpus``, write ``<out_dir>/<clip>.TextGrid``.

    The HMMs are trained on ``corpus`` itself, unless ``models`` (``hmm.load_models`` of
    ``models_from``) are given: then new sentences of a talker are aligned with the HMMs
    of that talker's corpus, which a handful of clips could not train. ``save_models``
    writes the HMMs used."""
    out_dir = Path(out_dir)
    if models is None:
        models, words, feats, history = train_models(corpus, cache, progress=progress, **train_args)
    else:
        words = [clip_words(c) for c in corpus.clips]
        check_phones(models, words, models_from or "the given file")
        feats, history = corpus_features(corpus, cache, progress), []
    out_dir.mkdir(parents=True, exist_ok=True)
    if save_models is not None:
        hmm.save_models(models, save_models)
    n_phones = 0
    for cw in track(words, "aligning", enabled=progress):
        phones: list[Interval] = []
        for w, sl, seg in segments_of(cw, feats[cw.clip.name]):
            phones += viterbi_phones(models, w, sl, seg)
        n_phones += len(phones)
        xmax = max(cw.words[-1].end, len(feats[cw.clip.name]) * HOP)
        word_tier = [Interval(w.start, w.end, SILENCE if w.word in ("sil", "sp") else w.word)
                     for w in cw.words]
        write_textgrid(out_dir / f"{cw.clip.name}.TextGrid", {"words": word_tier, "phones": phones}, xmax)
    return {"clips": len(words), "phones": n_phones, "hmm_phones": len(models.phones),
            "hmm": str(models_from) if models_from else "trained on this corpus",
            "log_likelihood_per_frame": [round(h, 4) for h in history], "output": str(out_dir)}


def sentence_phones(models: hmm.PhoneModels, cw: ClipWords, feats: np.ndarray,
                    slack: float) -> list[Interval]:
    """Phone intervals of a whole clip, every word kept within ``slack`` seconds of its
    corpus boundaries (slack 0: exactly the per-word alignment).

    The sentence is one left-to-right chain of the states of its words' phones (each
    word's pronunciation chosen by its own best score); a state of word w may only
    occupy frames whose times lie in [start(w) - slack, end(w) + slack).
    """
    segs = segments_of(cw, feats)
    if slack <= 0:
        return [iv for w, sl, seg in segs for iv in viterbi_phones(models, w, sl, seg)]
    index = models.index
    chain, owner = [], []                       # (phone id) per phone position, word per phone
    for k, (w, sl, seg) in enumerate(segs):
        pron, _path, _score = hmm.align_segment(models, seg)
        for p in pron:
            chain.append(index[p])
            owner.append(k)
    ids = np.array(chain)
    T = len(feats)
    ll = models.state_loglik(feats)[:, ids, :].reshape(T, -1)
    times = np.arange(T) * HOP
    allowed = np.zeros_like(ll, dtype=bool)
    for pos, k in enumerate(owner):
        w = segs[k][0]
        ok = (times >= w.start - slack) & (times < w.end + slack)
        allowed[:, pos * hmm.N_STATES:(pos + 1) * hmm.N_STATES] = ok[:, None]
    first, last = segs[0][1].start, segs[-1][1].stop
    ll = np.where(allowed, ll, -1e30)[first:last]
    path, _score = hmm.viterbi(ll, models.log_stay[ids].ravel())
    if path is None:
        return [iv for w, sl, seg in segs for iv in viterbi_phones(models, w, sl, seg)]
    pos = path // hmm.N_STATES
    out = []
    for p in range(len(ids)):
        frames = np.nonzero(pos == p)[0]
        a = segs[0][0].start if p == 0 else (first + frames[0]) * HOP - HOP / 2
        b = segs[-1][0].end if p == len(ids) - 1 else (first + frames[-1] + 1) * HOP - HOP / 2
        out.append(Interval(float(a), float(b), models.phones[ids[p]]))
    return out
