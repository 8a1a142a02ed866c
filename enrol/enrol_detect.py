"""``enrol --auto``'s detector on every training frame, resumable recording by recording.

Why every frame, and not only the frames that start the bootstrap: a model is as good
as the points it is trained on agree with the points it will be given. Trained on the
tracker's points (smooth, the model's own), an enrolled model keeps few modes and cannot
follow a detector's frame-to-frame placement; trained on the detector's, it learns that
placement as well as the talker, and it is also the better model when its own tracker
drives it (benchmarks/bench_enrol_grid.py, the README's "Your own talker"). The tracker
still runs on every frame: it fills the frames the detector misses and gives the
held-out frames their points.

Each recording's landmarks and scores are kept in ``WORK/detected/<clip>.npy`` and
``<clip>.scores.npy`` (``enrol.recording_cache``), keyed by the detector's version; the
held-out tail is not searched (NaN there). With a Dask client each recording still to
do is a task (``model.engine.in_order``), as tracking's are.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from facecast.enrol.enrol_inputs import Recording
from facecast.enrol.recording_cache import RecordingCache
from facecast.model.engine import in_order

Detections = dict[str, tuple[np.ndarray, np.ndarray]]     # clip -> (landmarks, scores)


@dataclass(frozen=True)
class DetectJob:
    """One recording's training frames to search (a Dask task, or a call here)."""

    video: Path
    train: int
    progress: bool


def detect_recording(job: DetectJob, detect_clip) -> list[np.ndarray]:
    """[landmarks (frames, 68, 2), scores (frames,)] float32 of one recording's training frames."""
    points, scores = detect_clip(job.video, frames=range(job.train), progress=job.progress)
    return [np.asarray(points, np.float32), np.asarray(scores, np.float32)]


def detect_recordings(recordings: list[Recording], folder: Path, detect_clip=None,
                      progress: bool = True, client=None) -> Detections:
    """The detector's (landmarks (frames, 68, 2), scores (frames,)) float32 of every
    training frame of each recording with one, NaN where no face (and in the held-out tail).
    ``client``: a ``distributed.Client`` to run each recording still to do on, one task each."""
    if detect_clip is None:
        from facecast.enrol import detect  # dlib: the facecast[landmarks] extra
        detect_clip, version = detect.detect_clip, detect.detector_version()
    else:
        version = f"given {getattr(detect_clip, '__qualname__', 'detector')}"
    cache = RecordingCache(folder, {"detector": version, "frames": "training"},
                           {"": (68, 2), ".scores": ()})
    wanted = [rec for rec in recordings if rec.train]
    earlier = {rec.name: cache.get(rec) for rec in wanted}
    todo = [rec for rec in wanted if earlier[rec.name] is None]
    # Here each recording shows its own bar; on a cluster, a line per recording done.
    jobs = [DetectJob(rec.video, rec.train, progress and client is None) for rec in todo]
    detected = in_order(detect_recording, jobs, (detect_clip,), client)
    out: Detections = {}
    for rec in wanted:
        kept = earlier[rec.name]
        if kept is None:
            kept = next(detected)
            cache.put(rec, kept)
            if progress and client is not None:
                print(f"facecast enrol: detected {rec.name} ({rec.train} frames)", file=sys.stderr)
        out[rec.name] = (kept[0], kept[1])
    return out


def confident(detections: Detections, min_confidence: float) -> dict[str, np.ndarray]:
    """Per clip, a bool (frames,): the detector found the face there at least this sure."""
    return {clip: np.isfinite(points).all(axis=(1, 2)) & (scores >= min_confidence)
            for clip, (points, scores) in detections.items()}


def sampled_labels(detections: Detections, count: int,
                   min_confidence: float) -> dict[tuple[str, int], np.ndarray]:
    """``count`` confident detections spread evenly over all of them, in timeline order
    (``detections`` in recording order): the labels of the small bootstrap model."""
    sure = confident(detections, min_confidence)
    frames = [(clip, int(i)) for clip in detections for i in np.flatnonzero(sure[clip])]
    if not frames:
        return {}
    chosen = np.unique(np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(np.int64))
    return {frames[k]: detections[frames[k][0]][0][frames[k][1]] for k in chosen}


def training_rows(tracked: np.ndarray, clip: str, detections: Detections,
                  min_confidence: float) -> tuple[np.ndarray, int]:
    """(rows, frames from the detector): the detector's points where it was sure, the
    tracker's elsewhere (NaN where both lost the face)."""
    rows = np.array(tracked, np.float32)
    if clip not in detections:
        return rows, 0
    points = detections[clip][0]
    sure = confident({clip: detections[clip]}, min_confidence)[clip]
    n = min(len(rows), len(sure))
    use = np.zeros(len(rows), bool)
    use[:n] = sure[:n]
    rows[use] = points[:n][use[:n]]
    return rows, int(use.sum())
