"""Checking a phone segmentation against the video: do the lips close inside /p b m/?

For every bilabial phone of a clip, the search window is the word it belongs to
(its frames k with k / fps inside the corpus word alignment, so every segmentation
is judged on the same frames); the frame in that window where the inner lips are
nearest (iBUG points 62 and 66, 0-based) is the closure. The phone passes when
that frame's time lies inside the aligned phone, give or take one frame. Frames
without landmarks are never chosen. Each of GRID's words holds at most one
bilabial, so the closure is unambiguous.

The window stays inside the word: at a sentence's edges the lips rest closed in
the silence beside it, and a window grown into that silence by two frames (as
this check first did) finds the resting mouth instead; every sentence-final
"please" failed so (GRID, HMM: 75.2 % of 266 bilabials pass, 53.0 % with the
growth).
"""

from __future__ import annotations

import numpy as np

from facecast.corpus.reader import Word
from facecast.speech.lexicon import BILABIALS
from facecast.speech.textgrid import Interval

UPPER_INNER, LOWER_INNER = 62, 66


def lip_gap(landmarks: np.ndarray) -> np.ndarray:
    """(frames,) distance between the inner-lip midpoints; NaN where there is no face."""
    return np.linalg.norm(landmarks[:, UPPER_INNER] - landmarks[:, LOWER_INNER], axis=1)


def closure_hits(phones: list[Interval], words: list[Word], landmarks: np.ndarray,
                 fps: float = 25.0, tolerance_frames: float = 1.0,
                 grow_frames: int = 0) -> list[bool]:
    """One bool per bilabial phone in ``phones``: did the lips close inside it?"""
    gap = lip_gap(np.asarray(landmarks, dtype=np.float64))
    n = len(gap)
    hits = []
    for ph in phones:
        if ph.label not in BILABIALS:
            continue
        mid = 0.5 * (ph.start + ph.end)
        word = next((w for w in words if w.start <= mid < w.end), None)
        if word is None:
            continue
        # the word's frames, k / fps in [start, end), grown by grow_frames each side
        a = max(int(np.ceil(word.start * fps - 1e-6)) - grow_frames, 0)
        b = min(int(np.ceil(word.end * fps - 1e-6)) - 1 + grow_frames, n - 1)
        window = gap[a:b + 1]
        if not np.any(np.isfinite(window)):
            continue
        k = a + int(np.nanargmin(window))
        t = k / fps
        tol = tolerance_frames / fps + 1e-9       # frame times are not exact in binary
        hits.append(bool(ph.start - tol <= t <= ph.end + tol))
    return hits


def bilabial_shares(corpus, align_dir) -> dict:
    """Share of /p b m/ whose lip closure falls inside the phone: the TextGrids in
    ``align_dir`` against an even split of each word (the baseline)."""
    from pathlib import Path

    from facecast.corpus.reader import read_landmarks
    from facecast.speech.align import clip_words, even_split
    from facecast.speech.textgrid import read_phones

    hmm_hits, even_hits = [], []
    for clip in corpus.clips:
        cw = clip_words(clip)
        lms = read_landmarks(clip)
        hmm_hits += closure_hits(read_phones(Path(align_dir) / f"{clip.name}.TextGrid"), cw.words, lms)
        even_hits += closure_hits(even_split(cw.words, cw.prons), cw.words, lms)
    return {"bilabials": len(hmm_hits),
            "bilabial_closure_share": round(float(np.mean(hmm_hits)), 4) if hmm_hits else None,
            "bilabial_closure_share_even_split": round(float(np.mean(even_hits)), 4) if even_hits else None}
