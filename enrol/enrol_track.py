"""Bootstrap tracking of every frame of the recordings, resumable clip by clip.

The model of the labelled frames tracks each recording from its first frame (the
face detector's start, or the frame's label if it has one), as ``facecast
bootstrap`` does. Each finished recording's tracked landmarks (NaN where the fit was
lost) are kept in ``WORK/tracked/<clip>.npy`` and listed in ``WORK/tracked/state.json``
with the labelled model's id and the video's size and time, so a run that stops is
resumed without tracking a finished recording again; a new labelled model or a
changed video is tracked afresh.

Each recording still to track is one job (``track_recording``), run here or as a Dask
task (``model.engine.in_order``); the landmarks come back in recording order, and only
this process writes the files and the state.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from facecast.corpus.reader import iter_video
from facecast.enrol.enrol_inputs import Recording
from facecast.enrol.recording_cache import RecordingCache
from facecast.model.combined import Model
from facecast.model.engine import in_order
from facecast.track.aam import FittingModel
from facecast.track.tracker import Tracker

from facecast.progress import Progress


@dataclasses.dataclass(frozen=True)
class TrackedRecording:
    """A recording (its frame count the frames decoded) and its tracked landmarks."""

    recording: Recording
    landmarks: np.ndarray      # (frames, 68, 2) float32, NaN rows where lost
    resumed: bool              # read back from an earlier run, not tracked now

    @property
    def lost(self) -> np.ndarray:
        return ~np.isfinite(self.landmarks).all(axis=(1, 2))


@dataclasses.dataclass(frozen=True)
class RecordingJob:
    """One recording to track from its first frame: its video, and how."""

    video: Path
    threshold: float
    start: np.ndarray | None = None      # its first frame's landmarks, where they are known


def track_recording(job: RecordingJob, model: Model, fitting: FittingModel,
                    on_frame=None) -> np.ndarray:
    """The tracked landmarks (frames, 68, 2) float32 of one recording, NaN rows where lost.
    ``on_frame`` is called after each frame (a progress bar, in one process)."""
    tracker = Tracker(model, fitting, threshold=job.threshold, start=job.start)
    lost = np.full((model.n_landmarks, 2), np.nan, np.float32)
    out = []
    for image in iter_video(job.video):
        result = tracker.track(image)
        out.append(lost if result.lost else result.landmarks.astype(np.float32))
        if on_frame is not None:
            on_frame()
    return np.stack(out)


def track_recordings(model: Model, fitting: FittingModel, recordings: list[Recording],
                     folder: Path, starts: dict[str, np.ndarray], threshold: float,
                     progress: bool = True, client=None):
    """Yield a TrackedRecording per recording, in order; each finished one is kept in ``folder``.

    ``starts`` maps a clip to the landmarks of its first frame, where they are known.
    ``client``: a ``distributed.Client`` to track the recordings on, one task each."""
    cache = RecordingCache(folder, {"labelled_model_id": model.model_id, "threshold": threshold},
                           {"": (model.n_landmarks, 2)})
    earlier = {rec.name: (cache.get(rec) or [None])[0] for rec in recordings}
    todo = [rec for rec in recordings if earlier[rec.name] is None]
    bar = Progress("tracking every frame", total=sum(r.frames for r in recordings), enabled=progress)
    # One process moves the bar frame by frame; a cluster's tasks, recording by recording.
    on_frame = bar.update if client is None else None
    jobs = [RecordingJob(rec.video, threshold, starts.get(rec.name)) for rec in todo]
    tracked = in_order(track_recording, jobs, (model, fitting, on_frame), client)
    for rec in recordings:
        rows = earlier[rec.name]
        resumed = rows is not None
        if rows is None:
            rows = next(tracked)
            cache.put(rec, [rows])
        if resumed or client is not None:
            bar.update(len(rows))
        # The frames decoded are the recording's frames, whatever its container declared.
        actual = dataclasses.replace(rec, frames=len(rows), train=min(rec.train, len(rows)))
        yield TrackedRecording(actual, rows, resumed)
    bar.close()
