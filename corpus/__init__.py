"""A talker's recordings: corpus folders, the synthetic talker, landmarks from other tools.

``reader`` (videos, per-frame landmarks, word alignments), ``synthetic`` (a
deterministic talker with exact landmarks), ``landmark_import`` (other tools' files).
"""

from facecast.lazy import lazy_exports

__all__, __getattr__ = lazy_exports(__name__, {
    ".reader": ["Corpus", "iter_labelled_frames", "open_corpus"],
    ".synthetic": ["write_synthetic_corpus"],
})
