"""Live video for ``facecast serve``: a file at its own rate, a capture device, a network URL.

    source = open_source("clip.mpg", loop=True)     # or "/dev/video0", "rtsp://...", "http://..."
    with Capture(source, stop) as frames:           # read in a thread, never left unread
        for frame in frames:                        # CapturedFrame(image, index, time)
            ...

Three kinds, all opened with PyAV:

=========  =====================================  ===========================  ==========
kind       what                                   frames are captured          ``loop``
=========  =====================================  ===========================  ==========
file       a video file                           at its own frame rate        yes
device     ``/dev/videoN`` (PyAV's v4l2 input)    as they arrive               an error
url        rtsp, rtmp, udp, rtp, tcp, srt         as they arrive               an error
url        http(s): a file if it has a duration   at its own rate (a file)     yes
           (else a live stream)                   (as they arrive)             (an error)
=========  =====================================  ===========================  ==========

A frame's ``index`` counts on across loops (the pts of a looped file continue) and its
``time`` (``time.monotonic()``) is when it was captured: the moment it is due at the
file's rate, or when it arrived. ``Capture`` reads in a thread into a queue of at most
``max_frames`` frames so that a live source is always read as it arrives (unread frames
would wait in kernel and socket buffers: a delay that only grows); past that the oldest
frame is dropped and counted. Opening a URL or device waits at most ``OPEN_TIMEOUT_S``,
and a live source that sends nothing for ``READ_TIMEOUT_S`` ends with an error.
"""

from __future__ import annotations

import re
import stat
import threading
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from urllib.parse import urlsplit, urlunsplit

import av
import numpy as np

from facecast.errors import FacecastError

__all__ = [
    "FILE_SCHEMES",
    "LIVE_SCHEMES",
    "MAX_QUEUE_FRAMES",
    "OPEN_TIMEOUT_S",
    "READ_TIMEOUT_S",
    "Capture",
    "CapturedFrame",
    "SourceError",
    "VideoSource",
    "open_source",
    "source_kind",
]

# Streams that are live by nature: they cannot start again.
LIVE_SCHEMES = frozenset({"rtsp", "rtsps", "rtmp", "rtmps", "udp", "rtp", "tcp", "srt"})
# Served files (a duration: played at their rate, can loop) or live streams (no duration).
FILE_SCHEMES = frozenset({"http", "https"})
DEVICE = re.compile(r"^/dev/video[0-9]+$")
OPEN_TIMEOUT_S = 10.0
READ_TIMEOUT_S = 5.0
# Frames waiting between the capture thread and the tracker: 2 s at 25 fps, 28 MB of
# 360x288 RGB (the tracker skips late frames long before; this is for a stalled consumer).
MAX_QUEUE_FRAMES = 50
# Live frame rates outside this range are not believed (a device reporting 0 or 90000).
RATE_RANGE = (Fraction(1), Fraction(240))

_AV_ERRORS = (av.error.FFmpegError, OSError, ValueError, EOFError, RuntimeError)


class SourceError(FacecastError, ValueError):
    """A video source cannot be opened or read, or cannot do what was asked (loop). Names it."""


@dataclass(frozen=True)
class CapturedFrame:
    image: np.ndarray      # (h, w, 3) uint8 RGB
    index: int             # the frame's place in the source, counting on across loops
    time: float            # time.monotonic() when it was captured (due at its rate, or arrived)


def source_kind(text: str) -> str | None:
    """"device", "url" or None (a path) for a SOURCE argument, from its form alone."""
    if DEVICE.match(text):
        return "device"
    if re.match(r"^[A-Za-z][A-Za-z0-9+.-]*://", text):
        return "url"
    return None


def _display_name(text: str) -> str:
    """What to call the source in messages and the stream's info: a URL without its password."""
    if source_kind(text) != "url":
        return Path(text).name or text
    parts = urlsplit(text)
    host = parts.hostname or ""
    if parts.port:
        host = f"{host}:{parts.port}"
    return urlunsplit((parts.scheme, host, parts.path, "", ""))


class VideoSource:
    """One video source; ``frames(stop)`` yields its frames at their capture times.

    Not thread-safe: one reader (``Capture``'s thread) at a time.
    """

    def __init__(self, location: str, kind: str, loop: bool = False, speed: float = 1.0):
        self.location, self.kind, self.loop = location, kind, bool(loop)
        self.name = _display_name(location)
        self.speed = float(speed)
        self._container, self._stream = self._open()
        scheme = urlsplit(location).scheme.lower() if kind == "url" else ""
        # A file, or a URL that declares a duration (a served file), is played at its own
        # rate; a device, a live scheme or a URL without a duration is taken as it arrives.
        self.live = kind == "device" or scheme in LIVE_SCHEMES or \
            (kind == "url" and self._container.duration is None)
        if self.live and self.loop:
            self.close()
            what = "a capture device" if kind == "device" else "a live stream"
            raise SourceError(f"--loop: {self.name} is {what}, which cannot start again")
        if self.live and self.speed != 1.0:
            self.close()
            raise SourceError(f"--speed: {self.name} is live: its frames come at their own pace")
        self.rate = self._rate(self._stream)

    def _open(self):
        """(container, first video stream), or SourceError naming the source."""
        kw: dict = {}
        if self.kind == "file":
            path = Path(self.location)
            if not path.exists():
                raise SourceError(f"{path}: no such file")
            if not path.is_file():
                raise SourceError(f"{path}: not a video file")
        elif self.kind == "device":
            try:
                st = Path(self.location).stat()
            except FileNotFoundError:
                raise SourceError(f"{self.location}: no such capture device (no camera there; "
                                  "the devices are /dev/video0, /dev/video1, ...)") from None
            except OSError as exc:
                raise SourceError(f"{self.location}: cannot open the capture device: "
                                  f"{exc.strerror or exc}") from None
            if not stat.S_ISCHR(st.st_mode):
                raise SourceError(f"{self.location}: not a capture device (not a character device)")
            kw = {"format": "v4l2", "timeout": (OPEN_TIMEOUT_S, READ_TIMEOUT_S)}
        else:
            scheme = urlsplit(self.location).scheme.lower()
            if scheme not in LIVE_SCHEMES | FILE_SCHEMES:
                raise SourceError(f"{self.name}: unsupported URL scheme {scheme!r} (one of "
                                  f"{', '.join(sorted(LIVE_SCHEMES | FILE_SCHEMES))})")
            kw = {"timeout": (OPEN_TIMEOUT_S, READ_TIMEOUT_S)}
            if scheme in ("rtsp", "rtsps"):
                kw["options"] = {"rtsp_transport": "tcp"}      # no lost UDP packets, no NAT trouble
        try:
            container = av.open(self.location, **kw)
        except _AV_ERRORS as exc:
            raise SourceError(f"{self.name}: cannot open: {exc}") from None
        if not container.streams.video:
            container.close()
            raise SourceError(f"{self.name}: no video stream")
        return container, container.streams.video[0]

    def _rate(self, stream) -> Fraction:
        for rate in (stream.average_rate, stream.guessed_rate, stream.base_rate):
            if rate and RATE_RANGE[0] <= Fraction(rate) <= RATE_RANGE[1]:
                return Fraction(rate)
        return Fraction(25)

    def frames(self, stop: threading.Event | None = None) -> Iterator[CapturedFrame]:
        """The frames, each at its capture time (paced at the file's rate, or as they come),
        looping if asked; ends when the source does or ``stop`` is set."""
        stop = stop or threading.Event()
        period = 1.0 / (float(self.rate) * self.speed)
        index, start = 0, None
        while not stop.is_set():
            decoded = 0
            for image in self._decode():
                if stop.is_set():
                    return
                if self.live:
                    captured = time.monotonic()
                else:
                    if start is None:
                        start = time.monotonic()
                    captured = start + index * period
                    while not stop.is_set() and time.monotonic() < captured:
                        stop.wait(min(captured - time.monotonic(), 0.1))
                yield CapturedFrame(image, index, captured)
                index += 1
                decoded += 1
            self.close()
            if not self.loop or decoded == 0:
                return
            # Reopened rather than seeked: MPEG program streams (GRID) seek unreliably.
            self._container, self._stream = self._open()

    def _decode(self) -> Iterator[np.ndarray]:
        n = 0
        try:
            packets = self._container.decode(self._stream)
            while True:
                try:
                    frame = next(packets)
                except StopIteration:
                    return
                n += 1
                yield frame.to_ndarray(format="rgb24")
        except _AV_ERRORS as exc:
            raise SourceError(f"{self.name}: cannot read frame {n}: {exc}") from None

    def close(self) -> None:
        if self._container is not None:
            try:
                self._container.close()
            except _AV_ERRORS:
                pass
            self._container = None


def open_source(text: str, loop: bool = False, speed: float = 1.0) -> VideoSource:
    """The source a SOURCE argument names: a device, a URL, or a video file."""
    kind = source_kind(text) or "file"
    if kind == "device" and loop:
        # Said before the device is looked for: it could not loop even if it were there.
        raise SourceError(f"--loop: {text} is a capture device, which cannot start again")
    if kind == "url" and loop and urlsplit(text).scheme.lower() in LIVE_SCHEMES:
        raise SourceError(f"--loop: {_display_name(text)} is a live stream, which cannot start again")
    return VideoSource(text, kind, loop, speed)


class Capture:
    """A source's frames read in a thread of their own into a bounded queue.

    Iterating gives the frames in order, waiting in 100 ms slices so that ``stop`` is
    seen; an error in the reading thread is raised here. ``dropped`` counts the frames
    that found the queue full (the oldest waiting frame goes). Once started, the source
    belongs to the reading thread, which closes it when it ends (PyAV containers are not
    to be used from two threads).
    """

    def __init__(self, source: VideoSource, stop: threading.Event | None = None,
                 max_frames: int = MAX_QUEUE_FRAMES):
        self.source, self.max_frames = source, max(1, int(max_frames))
        self.stop = stop or threading.Event()
        self.dropped = 0
        self._queue: deque[CapturedFrame] = deque()
        self._ready = threading.Condition()
        self._done, self._error = False, None
        self._quit = threading.Event()          # set by close: the reader ends
        self._thread = threading.Thread(target=self._read, name="facecast-capture", daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _read(self) -> None:
        try:
            for frame in self.source.frames(self._quit):
                with self._ready:
                    self._queue.append(frame)
                    if len(self._queue) > self.max_frames:
                        self._queue.popleft()
                        self.dropped += 1
                    self._ready.notify()
                if self.stop.is_set():
                    break
        except BaseException as exc:        # noqa: BLE001 (handed to the consumer, raised there)
            self._error = exc
        finally:
            self.source.close()
            with self._ready:
                self._done = True
                self._ready.notify()

    def __iter__(self) -> Iterator[CapturedFrame]:
        while not self.stop.is_set():
            with self._ready:
                if not self._queue and not self._done:
                    self._ready.wait(0.1)
                if self._queue:
                    frame = self._queue.popleft()
                elif self._done:
                    break
                else:
                    continue
            yield frame
        if self._error is not None and not self.stop.is_set():
            raise self._error

    def waiting(self) -> int:
        """Frames captured and not yet taken."""
        with self._ready:
            return len(self._queue)

    def finished(self) -> bool:
        """The reading thread has ended (the source ended, failed or was closed)."""
        with self._ready:
            return self._done

    def close(self) -> None:
        """End the reading thread: within a frame, or a read timeout for a stalled live
        source (it closes the source as it ends; a daemon thread, it never holds up exit)."""
        self._quit.set()
        if self._thread.is_alive():
            self._thread.join(0.5)
        elif self._thread.ident is None:            # never started: the source is still ours
            self.source.close()
