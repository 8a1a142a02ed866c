"""The parameters of an input: a corpus clip projected with its landmarks, or a parameter file.

Projection (``facecast.model.combined.project``) gives each labelled frame its pose
and c; the encoder, the publisher and the evaluations take clips this way when
they are not tracked (tracking: ``facecast.track.video.tracked_clip_params``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from facecast.corpus.reader import (Clip, Corpus, clip_hash, iter_labelled_frames, open_corpus,
                                    read_landmarks, video_rate)
from facecast.errors import CorpusError, ModelError
from facecast.model.combined import Model, project
from facecast.params import ParamFileError, Sequence, check_params_fit, load_params


@dataclass(frozen=True, eq=False)
class ClipParams:
    """One clip's frames (kept for rendering), landmarks and parameters."""

    clip: Clip
    images: list[np.ndarray]
    landmarks: list[np.ndarray]
    sequence: Sequence          # pts = frame index; frames without landmarks are gaps


def clip_params(model: Model, corpus: Corpus, keep_images: bool = True):
    """Yield a ClipParams per clip of ``corpus``, one clip in memory at a time."""
    for clip in corpus.clips:
        images, lms, poses, cs, pts = [], [], [], [], []
        for _name, index, image, landmarks in iter_labelled_frames(Corpus(corpus.root, (clip,)),
                                                                    progress=False):
            pose, c = project(model, image, landmarks)
            poses.append(pose)
            cs.append(c)
            pts.append(index)
            lms.append(landmarks)
            if keep_images:
                images.append(image)
        if poses:
            yield ClipParams(clip, images, lms, Sequence(np.array(poses), np.array(cs), np.array(pts),
                                                         len(read_landmarks(clip)),
                                                         rate=video_rate(clip)))


def input_params(model, path: Path, clip_name: str | None) -> tuple[Sequence, str, ClipParams | None]:
    """(parameters, name, clip or None) of a parameter file or of a corpus folder's clip
    (whose frames and landmarks a multi-segment model needs)."""
    if path.is_dir():
        corpus = open_corpus(path)
        clip = corpus.clip(clip_name) if clip_name else corpus.clips[0]
        items = list(clip_params(model, Corpus(corpus.root, (clip,)),
                                 keep_images=bool(getattr(model, "segments", ()))))
        if not items:
            raise ParamFileError(f"{clip.landmarks}: no frame with landmarks to encode")
        return items[0].sequence, clip.name, items[0]
    return check_params_fit(path, load_params(path), model), path.stem, None


def check_training_corpus(model: Model, corpus: Corpus) -> None:
    """CorpusError unless ``corpus`` holds ``model``'s training clips with the same content.

    The model's ``clip_hashes`` say what each training clip was; a corpus with the
    same clip names may hold other data (the bootstrap's tracked landmarks and the
    original ones, or another talker's clips of the same names).
    """
    clips = model.meta.get("clips") or []
    hashes = model.meta.get("clip_hashes")
    if hashes is None:
        return                      # a model older than clip hashes: nothing to check against
    if len(hashes) != len(clips):
        raise ModelError(f"the model lists {len(clips)} clips but {len(hashes)} clip hashes")
    wanted = sorted({int(c) for c, _ in model.training_frames}) if model.training_frames is not None \
        else range(len(clips))
    for i in wanted:
        if clip_hash(corpus.clip(clips[i])) != hashes[i]:
            raise CorpusError(f"{corpus.root}: clip {clips[i]!r} is not the one the model was "
                              f"built from (its video or landmarks differ)")
