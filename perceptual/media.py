"""The test's movies pre-rendered once, as JPEG frame strips a web page can play.

Each movie (a test movie of one clip, or the reference of one clip degraded at one
rung of the ladder) is one JPEG holding all its frames in a grid (``cols`` frames
a row); the page draws frame k of the strip 25 times a second. No video codec is
involved, so every browser plays it, and the reference shown at a slider position
is exactly the plugin's output at that level (to JPEG's precision, the same for
test and reference).

File names are hashes, so a participant cannot tell from the page which model a
movie comes from. The catalogue (``catalogue.json``) lists what each file is; a
media folder made for the same model and settings is reused, not re-rendered.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np

from facecast.model.combined import Model
from facecast.corpus.reader import Corpus
from facecast.files import write_bytes, write_text
from facecast.perceptual.movies import (MovieSpec, PerceptualError, degraded, held_out_clips,
                                        load_view, make_test_movie, project_view)
from facecast.progress import Progress

JPEG_QUALITY = 90
COLS = 10
VERSION = 2          # raise when what a movie looks like changes: old folders re-render


def write_strip(path: Path, frames: np.ndarray, cols: int = COLS) -> dict:
    """Write ``frames`` (n, h, w, 3) RGB as one JPEG grid; returns its geometry."""
    n, h, w, _ = frames.shape
    cols = min(cols, n)
    rows = -(-n // cols)
    sheet = np.full((rows * h, cols * w, 3), 128, np.uint8)
    for k, f in enumerate(frames):
        r, c = divmod(k, cols)
        sheet[r * h:(r + 1) * h, c * w:(c + 1) * w] = f
    ok, data = cv2.imencode(".jpg", np.ascontiguousarray(sheet[:, :, ::-1]),
                            [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise PerceptualError(f"{path}: cannot encode the frame strip")
    write_bytes(path, data.tobytes())   # an exclusive temporary file beside it, then renamed
    return {"file": path.name, "w": int(w), "h": int(h), "cols": int(cols), "n": int(n)}


def _name(key: str, *parts) -> str:
    return hashlib.sha256("/".join([key, *map(str, parts)]).encode()).hexdigest()[:20] + ".jpg"


def prepare_media(model: Model, corpus: Corpus, specs: list[MovieSpec], degradations: list[str],
                  media_dir: str | Path, n_clips: int = 3, n_levels: int = 21,
                  max_frames: int | None = None, progress: bool = True) -> dict:
    """Render every movie of the study into ``media_dir``; returns the catalogue."""
    settings = {"version": VERSION, "model_id": model.model_id, "corpus": str(corpus.root),
                "tests": [s.key for s in specs], "degradations": list(degradations),
                "n_clips": n_clips, "n_levels": n_levels, "max_frames": max_frames,
                "quality": JPEG_QUALITY}
    key = hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]
    media = Path(media_dir)
    media.mkdir(parents=True, exist_ok=True)
    catalogue_path = media / "catalogue.json"
    if catalogue_path.exists():
        try:
            old = json.loads(catalogue_path.read_text())
        except ValueError:
            old = {}
        if old.get("key") == key and all((media / f).exists() for f in _files(old)):
            return old
    clips = held_out_clips(model, corpus, n_clips)
    catalogue: dict = {"key": key, "settings": settings, "clips": [c.name for c in clips],
                       "fps": 25.0, "tests": {}, "refs": {d: {} for d in degradations},
                       "levels": [float(v) for v in np.linspace(0, 1, n_levels)],
                       "info": {}}
    total = len(clips) * (len(specs) + len(degradations) * n_levels)
    with Progress("rendering test movies", total, progress) as bar:
        for clip in clips:
            view = load_view(clip, max_frames=max_frames)
            catalogue["fps"] = view.fps
            params = project_view(model, view)
            for spec in specs:
                movie, info = make_test_movie(model, view, spec, params)
                entry = write_strip(media / _name(key, "test", clip.name, spec.key), movie)
                catalogue["tests"].setdefault(spec.key, {})[clip.name] = entry
                catalogue["info"].setdefault(spec.key, {})[clip.name] = info
                bar.update()
            for d in degradations:
                ladder = []
                for i, level in enumerate(catalogue["levels"]):
                    ladder.append(write_strip(media / _name(key, "ref", clip.name, d, i),
                                              degraded(view, d, level)))
                    bar.update()
                catalogue["refs"][d][clip.name] = ladder
    write_text(catalogue_path, json.dumps(catalogue, indent=1))
    return catalogue


def _files(catalogue: dict) -> list[str]:
    files = [e["file"] for per in catalogue.get("tests", {}).values() for e in per.values()]
    files += [e["file"] for per in catalogue.get("refs", {}).values()
              for ladder in per.values() for e in ladder]
    return files
