"""``facecast enrol``: from a new talker's videos to a model, in one command.

The steps, each reusing the function that does it elsewhere:

1. the videos (``enrol_inputs``): found, their frames counted, the last 10 % of the
   timeline held out (``enrol_inputs`` says exactly how, and why);
2. labelled frames: the labels given (a labels folder, ``enrol.labels``), or, with
   ``auto``, the landmark detector (``enrol.detect``): on every training frame
   (``detect="all"``, ``enrol_detect`` says why), ``AUTO_FRAMES`` of its confident
   detections spread evenly over them being the labels; or (``detect="sample"``) only on
   ``AUTO_FRAMES`` frames spread evenly over the training part of the timeline, its
   confident detections there the labels. They are written to ``WORK/auto-labels``, a
   labels folder ``facecast label`` can correct; labels in the held-out tail are dropped;
3. the model of the labelled frames (``model.build.build_model`` with ``frames``) and
   its fitting appearance, in ``WORK/labelled``;
4. bootstrap tracking of every frame (``enrol_track``, resumable per recording);
5. the training frames as a corpus, ``WORK/train`` (held-out and lost frames NaN): the
   tracked points, or with ``detect="all"`` the detector's wherever it was sure (and the
   tracked ones as ``WORK/train-tracked``, which the fitting appearance learns:
   ``write_split_corpora`` says why); the tracked held-out frames as ``WORK/held-out``;
6. the full model of ``WORK/train`` (``OUTPUT``, with the tracker's fitting appearance
   beside it), and optionally a segment model (``OUTPUT`` with ``.mam`` before its suffix)
   and the codec model (``OUTPUT.codec.fcm``, where ``serve OUTPUT`` looks for it;
   ``model.compact``, with a background plate from a training frame).

With a Dask client (``--scheduler``) step 2's detector (``detect="all"``) and step 4's
tracking run each recording as a task, and step 6's
builds run out of core on the cluster (``model.engine.DaskRunner``, their scratch textures in
``WORK``); the labelled model of step 3 is small and is built here.

The held-out frames are measured by ``facecast eval reconstruct OUTPUT WORK/held-out``
(the CLI runs it): each is projected with its tracked landmarks, rendered back and
compared with the video.
"""

from __future__ import annotations

import shutil
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from facecast.corpus.reader import open_corpus
from facecast.enrol.enrol_detect import Detections, detect_recordings, sampled_labels, training_rows
from facecast.enrol.enrol_inputs import (
    Recording,
    count_recordings,
    find_videos,
    split_recordings,
    write_corpus,
)
from facecast.enrol.enrol_track import TrackedRecording, track_recordings
from facecast.enrol.labels import read_labels, write_labels
from facecast.model.build import build_model
from facecast.model.compact import codec_model_path, save_compact
from facecast.model.modelio import save_model
from facecast.track.aam import FittingModel
from facecast.track.appearance import fitting_appearance, store_fitting_appearance
from facecast.track.tracker import DEFAULT_THRESHOLD

from facecast.errors import CorpusError, ModelError
from facecast.progress import Progress

# Frames the detector is run on with --auto: enough for the small model to see the
# talker's range of mouth, eyes and pose (the paper labels 50), few enough to take
# seconds. Spread evenly over the training part of the timeline.
AUTO_FRAMES = 100
# A detection scoring below this is not used as a label. The score is dlib's HOG
# detector's, 0 at its own decision threshold (enrol/detect.py), so by default every
# face it reports is taken; GRID-like frontal faces score about 2 (other-talkers: 2.0-2.5).
AUTO_MIN_CONFIDENCE = 0.0
# The fewest labelled (or tracked) training frames a model is built from: below this
# the small model cannot span even the mouth's opening, a blink and a turn of the head.
MIN_LABELLED = 5
# Where --auto runs the detector: "all" training frames (the default: its points train the
# model) or a "sample" of AUTO_FRAMES (a quarter of the time; the tracker's points train it).
DETECT_MODES = ("all", "sample")

Labels = dict[tuple[str, int], np.ndarray]


@dataclass(frozen=True)
class Enrolment:
    """What ``enrol`` did and wrote."""

    recordings: tuple[Recording, ...]       # frames = frames decoded
    labels_source: str                      # the labels folder, or "auto"
    labels_given: int                       # labels read, or confident detections
    labels_sampled: int                     # frames the detector ran on (0 without auto)
    detected_frames: int                    # training frames whose points are the detector's
    labelled_frames: int                    # those of them in the training part: the small model's
    labelled_model: Path
    lost: tuple[int, ...]                   # frames lost in tracking, per recording
    held_out_lost: int
    resumed: int                            # recordings whose tracking an earlier run had done
    model: Path
    model_id: str
    frames_used: int
    t_combined: int
    work: Path
    held_out: Path                          # the corpus of the held-out frames
    segment_model: Path | None = None
    codec_model: Path | None = None
    seconds: dict[str, float] = field(default_factory=dict)

    @property
    def frames(self) -> int:
        return sum(r.frames for r in self.recordings)

    @property
    def held_out_frames(self) -> int:
        return sum(r.held_out for r in self.recordings)

    def summary(self) -> dict:
        """The JSON fields of ``facecast enrol`` that do not need the held-out measure."""
        boundary = next((r for r in self.recordings if r.held_out), self.recordings[-1])
        out = {
            "frames": self.frames, "frames_used": self.frames_used, "lost_frames": sum(self.lost),
            "held_out_frames": self.held_out_frames, "held_out_lost": self.held_out_lost,
            "held_out_from": {"clip": boundary.name, "frame": boundary.train},
            "recordings": len(self.recordings), "labels": self.labels_source,
            "labelled_model": str(self.labelled_model),
            "labels_given": self.labels_given, "labelled_frames": self.labelled_frames,
            "t_combined": self.t_combined, "model": str(self.model), "model_id": self.model_id,
            "model_bytes": self.model.stat().st_size, "resumed_recordings": self.resumed,
            "work": str(self.work),
        }
        if self.labels_sampled:
            out["detector_frames"] = self.labels_sampled
            out["detected_training_frames"] = self.detected_frames
        if self.segment_model is not None:
            out.update(segment_model=str(self.segment_model),
                       segment_model_bytes=self.segment_model.stat().st_size)
        if self.codec_model is not None:
            out.update(codec_model=str(self.codec_model),
                       codec_model_bytes=self.codec_model.stat().st_size)
        out["step_seconds"] = {k: round(v, 1) for k, v in self.seconds.items()}
        return out


def beside(output: Path, tag: str) -> Path:
    """``talker.fcm`` -> ``talker.<tag>.fcm``: the other models enrol writes."""
    return output.with_name(f"{output.stem}.{tag}{output.suffix or '.fcm'}")


# --------------------------------------------------------------------------- labels


def given_labels(path, recordings: list[Recording]) -> Labels:
    """The labels folder at ``path``, checked against the recordings."""
    labels = read_labels(path)
    by_name = {r.name: r for r in recordings}
    for clip, frame in labels:
        if clip not in by_name:
            raise CorpusError(f"{path}: labels clip {clip!r}, which is none of the videos given "
                              f"(a clip is named after its video file, without the suffix)")
        if frame >= by_name[clip].frames:
            raise CorpusError(f"{path}: labels frame {frame} of {clip!r}, which has "
                              f"{by_name[clip].frames} frames")
    return labels


def sample_frames(recordings: list[Recording], count: int) -> list[tuple[str, int]]:
    """``count`` frames spread evenly over the training part of the timeline, in order."""
    total = sum(r.train for r in recordings)
    wanted = np.unique(np.linspace(0, total - 1, min(count, total)).round().astype(np.int64))
    out, start = [], 0
    for rec in recordings:
        out += [(rec.name, int(i - start)) for i in wanted if start <= i < start + rec.train]
        start += rec.train
    return out


def detected_labels(recordings: list[Recording], count: int, detect_clip=None,
                    min_confidence: float = AUTO_MIN_CONFIDENCE,
                    progress: bool = True) -> tuple[Labels, int]:
    """(labels, frames tried): the detector's confident landmarks on ``sample_frames``
    (``detect="sample"``: the detector runs on those frames only)."""
    if detect_clip is None:
        from facecast.enrol import detect  # dlib: the facecast[landmarks] extra
        detect_clip = detect.detect_clip
    sampled = sample_frames(recordings, count)
    labels: Labels = {}
    bar = Progress("detecting faces", total=len(sampled), enabled=progress)
    for rec in recordings:
        frames = [i for clip, i in sampled if clip == rec.name]
        if not frames:
            continue
        landmarks, confidence = detect_clip(rec.video, frames=frames, progress=False)
        for i in frames:
            if np.isfinite(landmarks[i]).all() and confidence[i] >= min_confidence:
                labels[(rec.name, i)] = np.asarray(landmarks[i], np.float32)
        bar.update(len(frames))
    bar.close()
    return labels, len(sampled)


def training_labels(labels: Labels, recordings: list[Recording], source: str) -> Labels:
    """The labels before the held-out tail; at least ``MIN_LABELLED`` of them."""
    train = {r.name: r.train for r in recordings}
    kept = {k: v for k, v in labels.items() if k[1] < train[k[0]]}
    if len(kept) < MIN_LABELLED:
        where = f"{len(labels)} labelled frames in {source}" if source != "auto" else \
            f"{len(labels)} frames where the detector found a face confidently"
        raise CorpusError(f"too few labelled frames: {len(kept)} of the {where} lie before "
                          f"the held-out tail (the last 10 % of the frames); at least "
                          f"{MIN_LABELLED} are needed")
    return kept


def _label_rows(rec: Recording, labels: Labels) -> np.ndarray:
    rows = np.full((rec.frames, 68, 2), np.nan, np.float32)
    for (clip, i), points in labels.items():
        if clip == rec.name:
            rows[i] = points
    return rows


# --------------------------------------------------------------------------- the steps


def _say(progress: bool, text: str) -> None:
    if progress:
        print(f"facecast enrol: {text}", file=sys.stderr)


def labelled_model(work: Path, recordings: list[Recording], labels: Labels, variance: float,
                   progress: bool):
    """(model with its id, fitting model) of the labelled frames, kept in ``WORK/labelled``."""
    folder = work / "labelled"
    write_corpus(folder, recordings, lambda rec: _label_rows(rec, labels))
    corpus = open_corpus(folder)
    small, _ = build_model(corpus, variance=variance, frames=sorted(labels), progress=progress)
    path = folder / "labelled.fcm"
    small = replace(small, model_id=save_model(small, path))
    appearance, _ = fitting_appearance(small, path, corpus, progress=progress)
    return small, FittingModel(small, appearance=appearance)


def split_rows(landmarks: np.ndarray, rec: Recording, held_out: bool) -> np.ndarray:
    """A recording's landmarks with only its training (or only its held-out) frames kept."""
    rows = np.array(landmarks, np.float32)
    if held_out:
        rows[:rec.train] = np.nan
    else:
        rows[rec.train:] = np.nan
    return rows


@dataclass(frozen=True)
class SplitCorpora:
    """The corpora enrol writes from the tracked (and detected) landmarks."""

    train: Path          # the training frames the full model learns
    held_out: Path       # the tracked held-out frames, scored
    fitting: Path        # the training frames the tracker's fitting appearance learns
    from_detector: int   # training frames of ``train`` whose points are the detector's


def write_split_corpora(work: Path, tracked: list[TrackedRecording], detections: Detections,
                        min_confidence: float) -> SplitCorpora:
    """``WORK/train``: the training frames' points, the detector's where it was sure (with
    ``detections``), else the tracker's; ``WORK/held-out``: the tracked held-out frames.

    With detections, the fitting appearance learns the tracked points instead
    (``WORK/train-tracked``): a gray appearance learnt on a detector's points holds that
    detector's misregistration among its modes, and the fit, which projects them out, then
    slides off the face (GRID: 3 of 20 new clips lost from the first frame; learnt on the
    tracked points of the same frames, none, and the tracker's points nearer the corpus's)."""
    rows = {t.recording.name: t.landmarks for t in tracked}
    train_rows, from_detector = {}, 0
    for t in tracked:
        train_rows[t.recording.name], n = training_rows(t.landmarks, t.recording.name, detections,
                                                        min_confidence)
        from_detector += n
    training = [t.recording for t in tracked if t.recording.train]
    train, held, fitting = work / "train", work / "held-out", work / "train-tracked"
    write_corpus(train, training, lambda rec: split_rows(train_rows[rec.name], rec, False))
    write_corpus(held, [t.recording for t in tracked if t.recording.held_out],
                 lambda rec: split_rows(rows[rec.name], rec, True))
    if detections:
        write_corpus(fitting, training, lambda rec: split_rows(rows[rec.name], rec, False))
    return SplitCorpora(train, held, fitting if detections else train, from_detector)


def _videos(videos) -> str:
    """The first video, and how many more: for messages about all of them."""
    more = len(videos) - 1
    return f"{videos[0]}" + (f" and {more} more video{'s' if more > 1 else ''}" if more else "")


def _check_tracked(tracked: list[TrackedRecording], detections: Detections) -> None:
    """A clear error when the face was (almost) never found: nothing to build a model of."""
    found = sum(int((~t.lost[:t.recording.train]).sum()) for t in tracked)
    found = max(found, sum(int(np.isfinite(points).all(axis=(1, 2)).sum())
                           for points, _ in detections.values()))
    if found < MIN_LABELLED:
        total = sum(t.recording.train for t in tracked)
        raise CorpusError(f"the face was never found: tracking kept {found} of the {total} "
                          f"training frames of {_videos([t.recording.video for t in tracked])} "
                          f"(at least {MIN_LABELLED} needed)")


def _build_runner(client):
    """The out-of-core build's runner on ``client``; None (this process) without one."""
    if client is None:
        return None
    from facecast.model.engine import DaskRunner

    return DaskRunner(client)


def enrol(inputs, output, labels=None, auto: bool = False, work=None, segments: str | None = None,
          compact: bool = False, variance: float = 0.95, threshold: float = DEFAULT_THRESHOLD,
          auto_frames: int | None = None, min_confidence: float = AUTO_MIN_CONFIDENCE,
          detect: str = "all", detect_clip=None, progress: bool = True, client=None) -> Enrolment:
    """Enrol a talker from ``inputs`` (videos and folders of them) into the model ``output``.

    ``labels``: a labels folder (or its labelled.txt), or ``auto``: the detector
    (``detect_clip``, default ``facecast.enrol.detect.detect_clip``) on ``detect``
    ("all" training frames or a "sample", ``DETECT_MODES``). ``work``: the
    working folder (default ``output`` with suffix ``.work``), kept for resuming and
    for inspection. ``segments``: also build this segment model (``"mam"``).
    ``compact``: also write the codec model of the full model. ``client``: a
    ``distributed.Client`` for the tracking and the full builds (see the module's docstring).
    """
    if (labels is None) == (not auto):
        raise ModelError("enrol: give either labels (a labels folder) or auto (the detector)")
    if detect not in DETECT_MODES:
        raise ModelError(f"enrol: detect {detect!r}: expected one of {', '.join(DETECT_MODES)}")
    output = Path(output)
    work = Path(work) if work is not None else output.with_suffix(".work")
    seconds: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(step: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        seconds[step] = now - clock
        clock = now

    videos = find_videos(inputs)
    recordings = split_recordings(count_recordings(videos, work, progress))
    lap("count")

    sampled, detections = 0, {}
    if auto and detect == "all":
        _say(progress, "detecting the face on every frame of the training part")
        detections = detect_recordings(recordings, work / "detected", detect_clip, progress, client)
        found = sampled_labels(detections, auto_frames or AUTO_FRAMES, min_confidence)
        sampled = sum(r.train for r in recordings)
    elif auto:
        _say(progress, "detecting the face on frames of the training part")
        found, sampled = detected_labels(recordings, auto_frames or AUTO_FRAMES, detect_clip,
                                         min_confidence, progress)
    if auto:
        if not found:
            # Detections with no face in them are nothing worth resuming from.
            shutil.rmtree(work / "detected", ignore_errors=True)
            raise CorpusError(f"a face was never found: the detector found none in the {sampled} "
                              f"frames it tried of {_videos(videos)}")
        write_labels(work / "auto-labels", found)
        source = "auto"
    else:
        found, source = given_labels(labels, recordings), str(labels)
    used = training_labels(found, recordings, source)
    lap("labels")

    _say(progress, f"the model of {len(used)} labelled frames")
    small, fitting = labelled_model(work, recordings, used, variance, progress)
    lap("labelled_model")

    _say(progress, "tracking every frame with it")
    starts = {clip: points for (clip, i), points in used.items() if i == 0}
    tracked = list(track_recordings(small, fitting, recordings, work / "tracked", starts,
                                    threshold, progress, client))
    _check_tracked(tracked, detections)
    split = write_split_corpora(work, tracked, detections, min_confidence)
    lap("track")

    _say(progress, "the full model of the tracked training frames")
    train_corpus = open_corpus(split.train)
    # On a cluster the textures go to WORK, which the workers share; here, where they did.
    runner, scratch = _build_runner(client), work if client is not None else None
    full, report = build_model(train_corpus, variance=variance, progress=progress,
                               runner=runner, scratch=scratch)
    full = replace(full, model_id=save_model(full, output))
    store_fitting_appearance(full, output, open_corpus(split.fitting), progress=progress)
    lap("build")

    segment_path = codec_path = None
    if segments is not None and segments != "whole":
        _say(progress, f"the {segments} segment model")
        segment_path = beside(output, segments)
        seg_model, _ = build_model(train_corpus, variance=variance, segments=segments,
                                   progress=progress, runner=runner, scratch=scratch)
        save_model(seg_model, segment_path)
        lap("segments")
    if compact:
        codec_path = codec_model_path(output)     # where `serve OUTPUT` looks for it
        # With the background plate of a training frame: a receiver draws the face into the
        # talker's own surroundings instead of grey (model/plate.py).
        save_compact(full, codec_path, plate_corpus=train_corpus)
        lap("compact")

    return Enrolment(
        recordings=tuple(t.recording for t in tracked), labels_source=source,
        labels_given=len(found), labels_sampled=sampled, detected_frames=split.from_detector,
        labelled_frames=len(used),
        labelled_model=work / "labelled" / "labelled.fcm",
        lost=tuple(int(t.lost.sum()) for t in tracked),
        held_out_lost=sum(int(t.lost[t.recording.train:].sum()) for t in tracked),
        resumed=sum(t.resumed for t in tracked), model=output, model_id=full.model_id,
        frames_used=report.frames_used, t_combined=full.t_combined, work=work, held_out=split.held_out,
        segment_model=segment_path, codec_model=codec_path, seconds=seconds)
