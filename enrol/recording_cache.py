"""Per-recording results kept in a folder, so an interrupted enrolment resumes.

A step that does one recording at a time (tracking it, or running the detector on it)
keeps each finished recording's arrays as ``FOLDER/<clip><suffix>.npy`` and lists it in
``FOLDER/state.json`` with the video's path, size and time and a key that says how
the arrays were made (the labelled model's id, the detector's version). A later run
with the same key reads a finished recording back instead of doing it again; a
changed video, a changed key, or an array that does not read back whole is done afresh.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from facecast.enrol.enrol_inputs import Recording, save_npy, video_signature

from facecast.files import write_text

STATE_FILE = "state.json"


class RecordingCache:
    """``FOLDER``'s finished recordings for one ``key`` (a JSON-able dict). ``layout`` maps
    each array's file suffix to its shape after the frame axis: ``{"": (68, 2)}`` is one
    array of landmarks per recording, in ``<clip>.npy``."""

    def __init__(self, folder: Path, key: dict, layout: dict[str, tuple[int, ...]]):
        self.folder, self.key, self.layout = Path(folder), key, layout
        self.folder.mkdir(parents=True, exist_ok=True)
        self.done = self._read_state()

    def _read_state(self) -> dict:
        try:
            state = json.loads((self.folder / STATE_FILE).read_text())
        except (OSError, ValueError):
            return {}
        if not isinstance(state, dict) or state.get("key") != self.key or \
                not isinstance(state.get("clips"), dict):
            return {}
        return state["clips"]

    def get(self, rec: Recording) -> list[np.ndarray] | None:
        """The float32 arrays an earlier run kept for ``rec`` (one per suffix of the layout,
        each of the frame count it recorded), or None if they are not still its own."""
        entry = self.done.get(rec.name)
        if not isinstance(entry, dict) or \
                {k: entry.get(k) for k in ("video", "size", "mtime_ns")} != video_signature(rec.video):
            return None
        arrays = []
        for suffix, shape in self.layout.items():
            try:
                array = np.load(self.folder / f"{rec.name}{suffix}.npy", allow_pickle=False)
            except (OSError, ValueError):
                return None
            if array.shape != (entry.get("frames"), *shape) or not np.issubdtype(array.dtype, np.floating):
                return None
            arrays.append(array.astype(np.float32))
        return arrays

    def put(self, rec: Recording, arrays: list[np.ndarray]) -> None:
        """Keep ``arrays`` (one per suffix of the layout) as ``rec``'s, each file whole, then list it."""
        for suffix, array in zip(self.layout, arrays, strict=True):
            save_npy(self.folder / f"{rec.name}{suffix}.npy", array)
        self.done[rec.name] = dict(video_signature(rec.video), frames=len(arrays[0]))
        write_text(self.folder / STATE_FILE,
                   json.dumps({"key": self.key, "clips": self.done}, indent=1) + "\n")
