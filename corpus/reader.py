"""Reading a training corpus: videos, per-frame landmarks and word alignments.

A corpus is a folder holding ``video/<clip>.<ext>`` (anything PyAV reads),
``landmarks/<clip>.npy`` or ``landmarks/<clip>/*.pts``, and optionally
``align/<clip>.align`` or ``align/<clip>.TextGrid``. Every problem with the
input is reported as :class:`~facecast.errors.CorpusError` naming the file.
"""

from __future__ import annotations

import hashlib
import math
import numbers
import re
from collections.abc import Iterable, Iterator
from contextlib import closing
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from facecast.errors import CorpusError
from facecast.progress import track

__all__ = [
    "Clip", "Word", "Corpus", "FrameReport",
    "open_corpus", "read_landmarks", "read_alignment", "count_frames",
    "iter_video", "iter_labelled_frames", "read_labelled_list", "clip_hash",
    "VIDEO_SUFFIXES", "list_videos",
]

# The file name endings taken for videos where a folder is given for its videos
# (``facecast landmarks``, ``label``, ``enrol``); a corpus's video/ takes any name.
VIDEO_SUFFIXES = frozenset({".mpg", ".mpeg", ".mp4", ".m4v", ".mkv", ".webm", ".avi", ".mov",
                            ".ts", ".mts", ".wmv", ".flv", ".ogv", ".3gp", ".dv", ".y4m"})

# GRID .align times count 1/1000 of a frame at 25 fps.
ALIGN_UNITS_PER_SECOND = 25000.0

_ALIGN_SUFFIXES = (".align", ".textgrid")

# av.error.FFmpegError covers everything libav reports; the builtins cover the
# odd Python-level failure (a file vanishing, a bad argument from a broken header).
_AV_ERRORS = (av.error.FFmpegError, OSError, ValueError, EOFError, RuntimeError)


@dataclass(frozen=True)
class Clip:
    """One clip of a corpus: its video, landmarks and (optional) word alignment."""

    name: str
    video: Path
    landmarks: Path          # .npy file or a folder of .pts
    alignment: Path | None


@dataclass(frozen=True)
class Word:
    """One aligned word; times in seconds."""

    start: float
    end: float
    word: str


@dataclass(frozen=True)
class Corpus:
    """A corpus folder and its clips, sorted by name."""

    root: Path
    clips: tuple[Clip, ...]

    def clip(self, name: str) -> Clip:
        """The clip called ``name``; CorpusError if there is none."""
        for c in self.clips:
            if c.name == name:
                return c
        raise CorpusError(f"{self.root}: no clip named {name!r}")


@dataclass
class FrameReport:
    """What iter_labelled_frames used and what it skipped."""

    frames_used: int = 0
    frames_skipped: int = 0           # frames with any non-finite landmark
    skipped: list[tuple[str, int]] = field(default_factory=list)

    def summary(self) -> str:
        """One line, e.g. ``"7464 frames used, 36 skipped (no landmarks)"``."""
        used = "frame" if self.frames_used == 1 else "frames"
        return (f"{self.frames_used} {used} used, "
                f"{self.frames_skipped} skipped (no landmarks)")


# --------------------------------------------------------------------------- corpus


def list_videos(inputs) -> list[Path]:
    """The video files named on a command line, in the order given: a file as given, a
    folder for its visible video files (by suffix, in name order), a corpus folder for
    those of its ``video/``. Clip names (file names without suffix) must be unique."""
    if isinstance(inputs, (str, Path)):
        inputs = [inputs]
    out: list[Path] = []
    for item in inputs:
        path = Path(item)
        if path.is_dir():
            folder = path / "video" if (path / "video").is_dir() else path
            try:
                found = sorted(p for p in folder.iterdir() if not p.name.startswith(".")
                               and p.suffix.lower() in VIDEO_SUFFIXES and p.is_file())
            except OSError as exc:
                raise CorpusError(f"{folder}: cannot list folder: {exc}") from None
            if not found:
                raise CorpusError(f"{folder}: no videos in this folder (looked for "
                                  f"{', '.join(sorted(VIDEO_SUFFIXES))})")
            out.extend(found)
        elif path.is_file():
            if path.name.startswith("."):
                raise CorpusError(f"{path}: a hidden file cannot be a corpus clip (open_corpus "
                                  f"skips hidden names); rename it")
            out.append(path)
        else:
            raise CorpusError(f"{path}: no such video or folder")
    if not out:
        raise CorpusError("no videos given")
    names: dict[str, Path] = {}
    for path in out:
        if path.stem in names and names[path.stem].resolve() != path.resolve():
            raise CorpusError(f"{path}: clip name {path.stem!r} is taken twice "
                              f"(also {names[path.stem]}); clips are named by file name")
        names[path.stem] = path
    return list(dict.fromkeys(out))


def _check_clips_arg(clips: object) -> int | None:
    if clips is None:
        return None
    # bool is an int subclass, but clips=True is surely a mistake.
    if isinstance(clips, bool) or not isinstance(clips, numbers.Integral):
        raise CorpusError(f"clips must be a positive int or None, got {clips!r}")
    if clips < 1:
        raise CorpusError(f"clips must be at least 1, got {clips}")
    return int(clips)


def _visible(path: Path) -> bool:
    return not path.name.startswith(".")


def open_corpus(root: str | Path, clips: int | None = None) -> Corpus:
    """List ``root/video`` and match each video to its landmarks and alignment by stem.

    ``clips=N`` keeps the first N clips in name order; only those are matched,
    so later clips may be incomplete. Landmarks or alignments with no video are
    ignored. Every file name in ``video/`` that is not hidden counts as a video.
    """
    limit = _check_clips_arg(clips)
    root = Path(root)
    if not root.is_dir():
        raise CorpusError(f"{root}: corpus folder not found")
    video_dir, lm_dir, align_dir = root / "video", root / "landmarks", root / "align"
    if not video_dir.is_dir():
        raise CorpusError(f"{video_dir}: video folder not found")

    videos: dict[str, Path] = {}
    try:
        entries = sorted(video_dir.iterdir())
    except OSError as e:
        raise CorpusError(f"{video_dir}: cannot list folder: {e}") from e
    for p in entries:
        if not (_visible(p) and p.is_file()):
            continue
        if p.stem in videos:
            raise CorpusError(f"{p}: two videos for clip {p.stem!r} "
                              f"(also {videos[p.stem].name})")
        videos[p.stem] = p
    if not videos:
        raise CorpusError(f"{video_dir}: no videos")

    names = sorted(videos)
    if limit is not None:
        names = names[:limit]

    if not lm_dir.is_dir():
        raise CorpusError(f"{lm_dir}: landmarks folder not found")

    out = []
    for name in names:
        video = videos[name]
        npy, folder = lm_dir / f"{name}.npy", lm_dir / name
        has_npy, has_folder = npy.is_file(), folder.is_dir()
        if has_npy and has_folder:
            raise CorpusError(f"{npy}: clip {name!r} has both {npy.name} and a "
                              f"folder {folder.name}/ of landmarks; keep one")
        if not (has_npy or has_folder):
            raise CorpusError(f"{video}: no landmarks (expected {npy} "
                              f"or a folder {folder}/ of .pts files)")
        out.append(Clip(name, video, npy if has_npy else folder,
                        _find_alignment(align_dir, name)))
    return Corpus(root, tuple(out))


def _find_alignment(align_dir: Path, name: str) -> Path | None:
    if not align_dir.is_dir():
        return None
    found = [p for p in (align_dir / f"{name}.align", align_dir / f"{name}.TextGrid",
                         align_dir / f"{name}.textgrid")
             if p.is_file()]
    # On case-insensitive file systems .TextGrid and .textgrid are the same file.
    found = list({p.resolve(): p for p in found}.values())
    if len(found) > 1:
        raise CorpusError(f"{found[0]}: clip {name!r} has more than one alignment "
                          f"({', '.join(p.name for p in found)}); keep one")
    return found[0] if found else None


# --------------------------------------------------------------------------- landmarks


def read_landmarks(clip: Clip | str | Path) -> np.ndarray:
    """Landmarks of a clip as float32 (frames, points, 2), x then y in pixels.

    Accepts a Clip or the path of a ``.npy`` file or of a folder of ``.pts``
    files. NaN marks a frame with no face. ``.pts`` files are read one per frame
    in natural name order (``2.pts`` before ``10.pts``), each line ``x y`` as
    written: no offset is applied, though iBUG files conventionally count
    pixels from 1.
    """
    path = Path(clip.landmarks if isinstance(clip, Clip) else clip)
    if path.is_dir():
        arr = _read_pts_folder(path)
    else:
        arr = _read_npy(path)
    return arr


CLIP_HASH_VERSION = b"facecast-clip-hash-1\0"


def clip_hash(clip: Clip) -> str:
    """SHA-256 (hex) of what a clip is: its video file's bytes and its landmarks' values.

    A model records this for every training clip instead of the corpus's path, so
    its id depends on the data alone (the same corpus in another folder builds the
    same model) and a published model does not say where it was made. The
    landmarks are hashed as float32 little-endian values with their shape, so a
    ``.npy`` file and a folder of ``.pts`` files holding the same points agree.
    """
    h = hashlib.sha256(CLIP_HASH_VERSION)
    try:
        with open(clip.video, "rb") as f:
            h.update(b"video %d\0" % clip.video.stat().st_size)
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    except OSError as e:
        raise CorpusError(f"{clip.video}: cannot read video: {e}") from e
    marks = np.array(read_landmarks(clip), dtype="<f4")
    marks[np.isnan(marks)] = np.nan       # one NaN bit pattern, whatever wrote the file
    h.update(b"landmarks %d %d\0" % marks.shape[:2])
    h.update(marks.tobytes())
    return h.hexdigest()


def _read_npy(path: Path) -> np.ndarray:
    try:
        arr = np.load(path, allow_pickle=False)
    except Exception as e:  # numpy raises many types for a bad file; all mean unreadable
        raise CorpusError(f"{path}: cannot read landmarks: {e}") from e
    if not isinstance(arr, np.ndarray):  # an .npz archive
        if hasattr(arr, "close"):
            arr.close()
        raise CorpusError(f"{path}: not a .npy array (an .npz archive?)")
    if not np.issubdtype(arr.dtype, np.floating):
        raise CorpusError(f"{path}: landmarks must be floating point, got dtype {arr.dtype}")
    if arr.ndim != 3 or arr.shape[2] != 2:
        raise CorpusError(f"{path}: landmarks must have shape (frames, points, 2), "
                          f"got {arr.shape}")
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise CorpusError(f"{path}: landmarks are empty, shape {arr.shape}")
    return np.ascontiguousarray(arr, dtype=np.float32)


def _natural_key(name: str) -> list:
    # re.split with a group alternates text, number, text..., so keys compare cleanly.
    return [int(t) if i % 2 else t.lower() for i, t in enumerate(re.split(r"(\d+)", name))]


def _read_pts_folder(folder: Path) -> np.ndarray:
    try:
        files = [p for p in folder.iterdir()
                 if p.is_file() and _visible(p) and p.suffix.lower() == ".pts"]
    except OSError as e:
        raise CorpusError(f"{folder}: cannot list folder: {e}") from e
    if not files:
        raise CorpusError(f"{folder}: no .pts files")
    files.sort(key=lambda p: _natural_key(p.name))
    frames = []
    for p in files:
        pts = _read_pts(p)
        if frames and len(pts) != len(frames[0]):
            raise CorpusError(f"{p}: {len(pts)} points, but {files[0].name} "
                              f"has {len(frames[0])}")
        frames.append(pts)
    return np.asarray(frames, dtype=np.float32)


def _read_pts(path: Path) -> np.ndarray:
    """One iBUG/menpo .pts file as float64 (points, 2)."""
    lines = read_text(path).splitlines()
    header: dict[str, str] = {}
    i = 0
    while i < len(lines) and lines[i].strip() != "{":
        line = lines[i].strip()
        i += 1
        if not line:
            continue
        key, sep, value = line.partition(":")
        if not sep:
            raise CorpusError(f"{path}:{i}: expected 'key: value' or '{{', got {line!r}")
        header[key.strip().lower()] = value.strip()
    if i == len(lines):
        raise CorpusError(f"{path}: no '{{' opening the points")
    try:
        n = int(header["n_points"])
    except KeyError:
        raise CorpusError(f"{path}: header has no n_points") from None
    except ValueError:
        raise CorpusError(f"{path}: bad n_points {header['n_points']!r}") from None
    points: list[tuple[float, float]] = []
    i += 1
    closed = False
    while i < len(lines):
        line = lines[i].strip()
        i += 1
        if not line:
            continue
        if line == "}":
            closed = True
            break
        parts = line.split()
        try:
            if len(parts) != 2:
                raise ValueError
            points.append((float(parts[0]), float(parts[1])))
        except ValueError:
            raise CorpusError(f"{path}:{i}: expected 'x y', got {line!r}") from None
    if not closed:
        raise CorpusError(f"{path}: no '}}' closing the points")
    for j in range(i, len(lines)):
        if lines[j].strip():
            raise CorpusError(f"{path}:{j + 1}: unexpected text after '}}'")
    if len(points) != n or n == 0:
        raise CorpusError(f"{path}: n_points is {n} but {len(points)} points follow")
    return np.array(points, dtype=np.float64)


def read_text(path: Path) -> str:
    try:
        data = path.read_bytes()
    except OSError as e:
        raise CorpusError(f"{path}: cannot read: {e}") from e
    # Praat writes TextGrids as UTF-16 when they hold non-ASCII text.
    if data.startswith((b"\xff\xfe", b"\xfe\xff")):
        encoding = "utf-16"
    else:
        encoding = "utf-8-sig"
    try:
        return data.decode(encoding)
    except UnicodeDecodeError as e:
        raise CorpusError(f"{path}: not {encoding} text: {e}") from e


# --------------------------------------------------------------------------- alignment


def read_alignment(path: str | Path) -> list[Word]:
    """Words of a GRID ``.align`` file or a Praat TextGrid, in file order.

    ``.align`` lines are ``start end word`` in 1/25000 s. A TextGrid may be in
    long or short text format; the IntervalTier named "words" is read if there
    is one, else the first IntervalTier, and intervals with empty text dropped.
    """
    path = Path(path)
    text = read_text(path)
    if path.suffix.lower() == ".textgrid" or text.lstrip().startswith("File type"):
        return _parse_textgrid(path, text)
    return _parse_align(path, text)


def _parse_align(path: Path, text: str) -> list[Word]:
    words = []
    for n, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        try:
            if len(parts) != 3:
                raise ValueError("expected 'start end word'")
            start, end = float(parts[0]), float(parts[1])
            if not (math.isfinite(start) and math.isfinite(end)):
                raise ValueError("times must be finite")
            if start < 0 or end < start:
                raise ValueError("need 0 <= start <= end")
        except ValueError as e:
            raise CorpusError(f"{path}:{n}: malformed alignment line {line.strip()!r}: {e}") from None
        words.append(Word(start / ALIGN_UNITS_PER_SECOND, end / ALIGN_UNITS_PER_SECOND, parts[2]))
    return words


_NUMBER_START = set("0123456789+-.")
_NUMBER_RE = re.compile(r"\S+")
_LABEL_RE = re.compile(r'[^\s=:?"\[<!]+')


class _Flag(str):
    """A TextGrid ``<exists>``/``<absent>`` token, kept apart from quoted strings."""


def textgrid_tokens(path: Path, text: str) -> list[tuple[int, object]]:
    """The values of a TextGrid, ignoring labels, as (line number, value).

    Values are float, str (a quoted string) or a ``<flag>``; labels such as
    ``xmin =`` and ``item [1]:`` are skipped, so long and short format give the
    same token stream, as they do in Praat.
    """
    tokens: list[tuple[int, object]] = []
    i, line, n = 0, 1, len(text)
    while i < n:
        c = text[i]
        if c == "\n":
            line += 1
            i += 1
        elif c.isspace() or c in "=:?":
            i += 1
        elif c == '"':
            start_line, j, parts = line, i + 1, []
            while True:
                k = text.find('"', j)
                if k < 0:
                    raise CorpusError(f"{path}:{start_line}: unterminated string")
                parts.append(text[j:k])
                line += text.count("\n", j, k)
                if text.startswith('"', k + 1):  # "" is an escaped quote
                    parts.append('"')
                    j = k + 2
                else:
                    i = k + 1
                    break
            tokens.append((start_line, "".join(parts)))
        elif c == "!":  # comment to end of line
            k = text.find("\n", i)
            i = n if k < 0 else k
        elif c == "[":
            k = text.find("]", i)
            if k < 0:
                raise CorpusError(f"{path}:{line}: unclosed '['")
            line += text.count("\n", i, k)
            i = k + 1
        elif c == "<":
            k = text.find(">", i)
            if k < 0:
                raise CorpusError(f"{path}:{line}: unclosed '<'")
            tokens.append((line, _Flag(text[i:k + 1])))
            i = k + 1
        elif c in _NUMBER_START:
            m = _NUMBER_RE.match(text, i)
            word = m.group(0)
            try:
                value = float(word)
            except ValueError:
                raise CorpusError(f"{path}:{line}: bad number {word!r}") from None
            tokens.append((line, value))
            i = m.end()
        else:  # a label word: skip to the next separator
            m = _LABEL_RE.match(text, i)
            i = m.end() if m else i + 1
    return tokens


def _parse_textgrid(path: Path, text: str) -> list[Word]:
    tokens = textgrid_tokens(path, text)
    pos = 0

    def take(kind: type, what: str):
        nonlocal pos
        if pos >= len(tokens):
            last = tokens[-1][0] if tokens else 1
            raise CorpusError(f"{path}:{last}: file ends where {what} was expected")
        line, value = tokens[pos]
        if not isinstance(value, kind) or (kind is str and isinstance(value, _Flag)):
            raise CorpusError(f"{path}:{line}: expected {what}, got {value!r}")
        pos += 1
        return line, value

    def count(what: str) -> int:
        line, value = take(float, what)
        if not math.isfinite(value) or value < 0 or value != int(value):
            raise CorpusError(f"{path}:{line}: {what} must be a count, got {value!r}")
        return int(value)

    line, ftype = take(str, 'the file type "ooTextFile"')
    if ftype != "ooTextFile":
        raise CorpusError(f"{path}:{line}: not a Praat text file (file type {ftype!r})")
    line, oclass = take(str, 'the object class "TextGrid"')
    if oclass != "TextGrid":
        raise CorpusError(f"{path}:{line}: not a TextGrid (object class {oclass!r})")
    take(float, "xmin")
    take(float, "xmax")
    line, flag = take(_Flag, "<exists> or <absent>")
    if flag == "<absent>":
        raise CorpusError(f"{path}:{line}: the TextGrid has no tiers")
    if flag != "<exists>":
        raise CorpusError(f"{path}:{line}: expected <exists>, got {flag!r}")
    tiers: list[tuple[str, list[Word]]] = []
    for _ in range(count("the number of tiers")):
        line, cls = take(str, "a tier class")
        _, name = take(str, "a tier name")
        take(float, "tier xmin")
        take(float, "tier xmax")
        n = count("the number of intervals")
        if cls == "IntervalTier":
            words = []
            for _ in range(n):
                line, start = take(float, "interval xmin")
                _, end = take(float, "interval xmax")
                _, label = take(str, "interval text")
                if not (0 <= start <= end) or not math.isfinite(end):
                    raise CorpusError(f"{path}:{line}: bad interval {start}..{end}")
                if label.strip():
                    words.append(Word(start, end, label.strip()))
            tiers.append((name, words))
        elif cls == "TextTier":
            for _ in range(n):
                take(float, "point time")
                take(str, "point mark")
        else:
            raise CorpusError(f"{path}:{line}: unknown tier class {cls!r}")
    if not tiers:
        raise CorpusError(f"{path}: no IntervalTier")
    for name, words in tiers:
        if name == "words":
            return words
    return tiers[0][1]


# --------------------------------------------------------------------------- video


def _video_path(clip: Clip | str | Path) -> Path:
    return Path(clip.video if isinstance(clip, Clip) else clip)


def _open_video(path: Path):
    """An open container and its first video stream."""
    if not path.is_file():
        raise CorpusError(f"{path}: video not found")
    try:
        container = av.open(str(path))
    except _AV_ERRORS as e:
        raise CorpusError(f"{path}: cannot read video: {e}") from e
    if not container.streams.video:
        container.close()
        raise CorpusError(f"{path}: no video stream")
    stream = container.streams.video[0]
    # FFmpeg conceals damage by default: an MPEG-1 file cut short decodes as a shorter
    # clip without a word. A corpus must be whole (its landmarks count its frames), so
    # damage is an error here, as it is for an MP4 cut short.
    stream.codec_context.options = {"err_detect": "explode"}
    return container, stream


def _decode(path: Path, container, stream) -> Iterator[av.VideoFrame]:
    """Decoded frames one at a time; closes the container when done or abandoned."""
    try:
        frames = container.decode(stream)
        n = 0
        while True:
            try:
                frame = next(frames)
            except StopIteration:
                break
            except _AV_ERRORS as e:
                raise CorpusError(f"{path}: cannot decode video frame {n}: {e}") from e
            n += 1
            yield frame
        if n == 0:
            raise CorpusError(f"{path}: no video frames could be decoded")
    finally:
        container.close()


def _frames(clip: Clip | str | Path) -> Iterator[av.VideoFrame]:
    path = _video_path(clip)
    container, stream = _open_video(path)
    return _decode(path, container, stream)


def _to_rgb(path: Path, frame: av.VideoFrame, index: int) -> np.ndarray:
    try:
        return frame.to_ndarray(format="rgb24")
    except _AV_ERRORS as e:
        raise CorpusError(f"{path}: cannot convert video frame {index} to RGB: {e}") from e


def count_frames(clip: Clip | str | Path) -> int:
    """Frames in a clip's video: from the container if it records them, else by decoding."""
    path = _video_path(clip)
    container, stream = _open_video(path)
    try:
        declared = int(stream.frames)
    except _AV_ERRORS:
        declared = 0
    if declared > 0:
        container.close()
        return declared
    # MPEG program streams and Matroska record no count, so decode (cheap at GRID size).
    return sum(1 for _ in _decode(path, container, stream))


def iter_video(clip: Clip | str | Path) -> Iterator[np.ndarray]:
    """Stream a clip's video as uint8 RGB (H, W, 3) frames, one decoded at a time.

    The file is opened at once, so a missing or unreadable file raises here;
    a frame that cannot be decoded raises when it is reached.
    """
    path = _video_path(clip)
    frames = _frames(path)

    def generate() -> Iterator[np.ndarray]:
        with closing(frames):  # an abandoned stream releases its file at once
            for i, frame in enumerate(frames):
                yield _to_rgb(path, frame, i)

    return generate()


def video_rate(clip: Clip | str | Path) -> Fraction:
    """The frame rate a video declares (25 if it declares none)."""
    path = _video_path(clip)
    try:
        with av.open(str(path)) as container:
            rate = container.streams.video[0].average_rate if container.streams.video else None
    except (av.error.FFmpegError, OSError, ValueError) as exc:
        raise CorpusError(f"{path}: cannot read video: {exc}") from None
    return Fraction(rate) if rate else Fraction(25)


# --------------------------------------------------------------------------- labelled frames


def select_frames(corpus: Corpus, frames: Iterable[tuple[str, int]]) -> dict[str, set[int]]:
    names = {c.name for c in corpus.clips}
    wanted: dict[str, set[int]] = {}
    for item in frames:
        try:
            name, index = item
        except (TypeError, ValueError):
            raise CorpusError(f"frames: expected (clip, frame) pairs, got {item!r}") from None
        if name not in names:
            raise CorpusError(f"frames: no clip named {name!r} in {corpus.root}")
        if isinstance(index, bool) or not isinstance(index, numbers.Integral) or index < 0:
            raise CorpusError(f"frames: bad frame index {index!r} for clip {name!r}")
        wanted.setdefault(name, set()).add(int(index))
    return wanted


def iter_labelled_frames(
    corpus: Corpus,
    report: FrameReport | None = None,
    progress: bool = True,
    frames: Iterable[tuple[str, int]] | None = None,
) -> Iterator[tuple[str, int, np.ndarray, np.ndarray]]:
    """Yield (clip, frame index, RGB uint8 (H, W, 3), landmarks float64 (points, 2)).

    Frames whose landmarks are not all finite are skipped and counted in
    ``report``. With ``frames``, only those (clip, frame) pairs are yielded, in
    corpus order, decoding only the clips named and each only up to its last
    wanted frame (so a surplus of video frames after it goes unnoticed).
    """
    if report is None:
        report = FrameReport()
    wanted = None if frames is None else select_frames(corpus, frames)
    clips = [c for c in corpus.clips if wanted is None or c.name in wanted]
    n_points: int | None = None
    first_lm: Path | None = None

    for clip in track(clips, "reading corpus", enabled=progress):
        lm = read_landmarks(clip)
        if n_points is None:
            n_points, first_lm = lm.shape[1], clip.landmarks
        elif lm.shape[1] != n_points:
            raise CorpusError(f"{clip.landmarks}: {lm.shape[1]} landmark points, but "
                              f"{first_lm} has {n_points}")
        want = None if wanted is None else wanted[clip.name]
        if want is not None and max(want) >= len(lm):
            raise CorpusError(f"{clip.landmarks}: frame {max(want)} requested but the "
                              f"landmarks have only {len(lm)} frames")
        last = len(lm) - 1 if want is None else max(want)
        finite = np.isfinite(lm).all(axis=(1, 2))

        decoded = 0
        with closing(_frames(clip)) as video:
            for index, frame in enumerate(video):
                decoded = index + 1
                if index >= len(lm):
                    raise CorpusError(
                        f"{clip.video}: video has more frames than the {len(lm)} "
                        f"landmark frames in {clip.landmarks}")
                if want is None or index in want:
                    if not finite[index]:
                        report.frames_skipped += 1
                        report.skipped.append((clip.name, index))
                    else:
                        image = _to_rgb(clip.video, frame, index)
                        points = lm[index].astype(np.float64)
                        _check_inside(clip, index, points, image.shape)
                        report.frames_used += 1
                        yield clip.name, index, image, points
                if want is not None and index >= last:
                    break
        if decoded < last + 1 or (want is None and decoded != len(lm)):
            raise CorpusError(
                f"{clip.video}: video has {decoded} frames but {clip.landmarks} "
                f"has {len(lm)} landmark frames")


def _check_inside(clip: Clip, index: int, points: np.ndarray, shape: tuple) -> None:
    # Landmarks more than one image size outside the picture mean wrong units or
    # a swapped axis, not a face partly out of frame.
    h, w = shape[:2]
    x, y = points[:, 0], points[:, 1]
    if (x < -w).any() or (x > 2 * w).any() or (y < -h).any() or (y > 2 * h).any():
        raise CorpusError(
            f"{clip.landmarks}: frame {index}: landmarks lie far outside the "
            f"{w}x{h} image (x {x.min():.0f}..{x.max():.0f}, y {y.min():.0f}..{y.max():.0f})")


# --------------------------------------------------------------------------- labelled list


def read_labelled_list(path: str | Path) -> list[tuple[str, int]]:
    """(clip, frame) pairs from lines ``clip frame`` (0-based); ``#`` starts a comment."""
    path = Path(path)
    out = []
    for n, line in enumerate(read_text(path).splitlines(), 1):
        body = line.split("#", 1)[0]
        parts = body.split()
        if not parts:
            continue
        try:
            if len(parts) != 2:
                raise ValueError("expected 'clip frame'")
            index = int(parts[1])
            if index < 0:
                raise ValueError("frame index must be >= 0")
        except ValueError as e:
            raise CorpusError(f"{path}:{n}: bad line {line.strip()!r}: {e}") from None
        out.append((parts[0], index))
    return out


def held_out_corpus(model, corpus: Corpus, limit: int | None = None) -> Corpus:
    """The clips of ``corpus`` the model was not trained on (``model.meta["clips"]``), the first ``limit``.

    The one definition of "held out" that every evaluation uses."""
    trained = set(model.meta.get("clips", []))
    clips = tuple(c for c in corpus.clips if c.name not in trained)[:limit]
    if not clips:
        raise CorpusError(f"{corpus.root}: no held-out clips; the model was trained on all "
                          f"{len(trained)} clips it names")
    return Corpus(corpus.root, clips)
