"""The jitter buffer and display clock: decoded frames in, parameter vectors at display times out.

Clock. The first frame a session decodes (pts ``p0``, arriving at ``a``) anchors
it: output frame ``k`` (``k0`` the first of the session, ``F`` the output rate) is
due at ``a + delay + (k - k0) / F`` and shows stream time
``s_k = p0 + (k - k0) * fps / F``, ``delay = jitter_frames / fps``. The display
therefore follows the stream's time stamps exactly, whatever the arrival jitter,
as long as frames arrive less than ``delay`` late; a restarted publisher (a new
session) re-anchors and output frames continue without a jump in ``k``. A frame
arriving more than half a frame earlier than the anchor predicts moves the anchor
earlier (the first frame may have been delayed: a model fetched, a backlog), so
the delay settles on the fastest path; the display then catches up by showing the
frames now due at once. It slows down to a later anchor only when every frame of
the last ``LATE_RESET_SECONDS`` arrived too late to be shown (a clock moved too early,
say by a frame whose pts was wrong): it re-anchors at the newest frame, counted in
``reanchored_late``; shorter lateness is the jitter buffer's and concealment's.

Sampling at ``s``. If the frames on both sides of ``s`` (``floor`` and ``ceil``)
were decoded, the interpolator fills between them (frame-rate conversion;
exact at their own pts). Otherwise the frame is **concealed**: the interpolator
gets the known frames nearest on each side, so a lost packet is filled from its
neighbours once the next one has arrived (within the jitter buffer's delay), or,
if nothing after ``s`` has arrived, extrapolated at most ``max_extrapolate``
frames beyond the last decoded one and held there.

Limits (spec/wire.md, "Limits"). A frame whose pts lies more than ``max_gap``
(``MAX_PTS_GAP``, 250 frame periods) before or after the stream time now due is no
jitter: it **re-anchors** the timeline at that frame, as a new session does (the
frames held are dropped, output frames continue without a jump in ``k``, the
frames in the gap are never emitted), counted in ``reanchored_gaps``. So one
packet whose pts jumps by 2**34 moves the display to it instead of leaving
2**34 frames due at once; and the anchor, which a frame arriving early moves
earlier, can move by at most ``max_gap`` frame periods plus the delay.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from facecast.params import FrameParams

__all__ = ["Timeline", "Sample"]

_EPS = 1e-6

MAX_PTS_GAP = 250       # frame periods (10 s at 25 fps): a larger pts jump re-anchors
# Seconds of frames that all arrived after their display time before the display clock is
# moved later (re-anchored at the newest frame): without it, one frame that moved the clock
# early (a wrong pts) left every later frame late for the rest of the session.
LATE_RESET_SECONDS = 2.0


@dataclass(frozen=True, eq=False)
class Sample:
    """The frame at one display time, and how it was made.

    ``frame.pts`` is the output frame's index (at ``out_fps``); pose and c are
    interpolated at ``stream_time``; segment weights are not interpolated (a segment
    opens and closes with its flag), so ``frame.segments`` are those of the newest
    decoded frame at or before it.
    """

    index: int
    stream_time: float
    frame: FrameParams
    concealed: bool
    newest_send_us: int | None     # send time of the newest decoded frame it used (latency)
    due: float                     # when it should be shown (receiver clock)


class Timeline:
    """Decoded frames of the current session, and the display clock over them."""

    def __init__(self, interpolator, rate: float, out_fps: float | None = None,
                 jitter_frames: int = 3, max_extrapolate: float = 2.0, keep_frames: int = 32,
                 max_gap: int = MAX_PTS_GAP):
        self.interp = interpolator
        self.rate = float(rate)
        self.out_fps = float(out_fps or rate)
        self.delay = jitter_frames / self.rate
        self.max_extrapolate = max_extrapolate
        self.keep = keep_frames
        self.max_gap = max(int(max_gap), keep_frames)
        self.frames: dict[int, tuple[np.ndarray, int, tuple]] = {}   # pts -> (vector, send_us, segments)
        self.session: int | None = None
        self.anchor: tuple[float, int, int] | None = None      # (arrival, p0, k0)
        self.next_index = 0
        self.last_vector: np.ndarray | None = None
        self.last_segments: tuple = ()
        self.last_pts: int | None = None
        self.reanchored = 0
        self.reanchored_gaps = 0       # pts jumps of more than max_gap: the timeline re-anchored
        self.reanchored_late = 0       # every frame late for LATE_RESET_SECONDS: re-anchored later
        self._late_since: float | None = None   # arrival of the first of the frames all late since

    def set_rate(self, rate: float, out_fps: float | None, jitter_frames: int) -> None:
        self.rate = float(rate)
        self.out_fps = float(out_fps or rate)
        self.delay = jitter_frames / self.rate

    def add(self, session: int, frame: FrameParams, send_us: int, arrival: float) -> None:
        """A decoded frame (its pts on the session's timeline) that arrived at ``arrival``."""
        pts, vector = frame.pts, frame.vector
        if session != self.session:                    # a restart: a new timeline, same output
            self.session = session
            self.frames.clear()
            self.anchor = None
            self.last_pts = None
            self._late_since = None
        if self.frames and len(next(iter(self.frames.values()))[0]) != len(vector):
            self.frames.clear()                         # a new header changed n_c mid-session
        if self.anchor is not None and abs(pts - self.stream_time(self.next_index)) > self.max_gap:
            # Not jitter: a jump of the stream's clock (or a hostile pts). Start again at this
            # frame, as a new session does, without emitting the frames in between.
            self.frames.clear()
            self.anchor = None
            self.last_pts = None
            self.reanchored_gaps += 1
        if self.anchor is not None:
            a, p0, k0 = self.anchor
            late = arrival > a + self.delay + (pts - p0) / self.rate
            if not late:
                self._late_since = None
            elif self._late_since is None:
                self._late_since = arrival
            elif arrival - self._late_since >= LATE_RESET_SECONDS:
                self.anchor, self._late_since = None, None
                self.reanchored_late += 1
        if self.anchor is None:
            self.anchor = (arrival, pts, self.next_index)
            self._late_since = None
        else:
            if pts < self.stream_time(self.next_index) - self.keep:
                return                                  # hopelessly late
            # A frame that arrives earlier, against the stream clock, than the anchor says
            # frames arrive: the anchor was set by a delayed frame (a backlog after the
            # model loaded, a slow first hop). Move the display clock earlier to match,
            # so latency is set by the fastest path, not by the first frame's luck.
            a, p0, k0 = self.anchor
            expected = a + (pts - p0) / self.rate
            if arrival < expected - 0.5 / self.rate:
                self.anchor = (a - (expected - arrival), p0, k0)
                self.reanchored += 1
        self.frames[pts] = (vector, send_us, tuple(frame.segments))
        self.last_pts = pts if self.last_pts is None else max(self.last_pts, pts)
        if len(self.frames) > 2 * self.keep:
            horizon = self.stream_time(self.next_index) - self.keep
            for p in [p for p in self.frames if p < horizon]:
                del self.frames[p]

    @property
    def started(self) -> bool:
        return self.anchor is not None or self.last_vector is not None

    def stream_time(self, k: int) -> float:
        """The stream time (in stream frames) that output frame ``k`` shows."""
        arrival, p0, k0 = self.anchor
        return p0 + (k - k0) * self.rate / self.out_fps

    def due_time(self, k: int | None = None) -> float | None:
        """When output frame ``k`` (default the next) is due, or None before any frame."""
        k = self.next_index if k is None else k
        if self.anchor is None:
            return None
        arrival, p0, k0 = self.anchor
        return arrival + self.delay + (k - k0) / self.out_fps

    def pop(self) -> Sample | None:
        """The next output frame (whether or not it is due yet); None before the first frame."""
        if self.anchor is None:
            if self.last_vector is None:
                return None
            # Between sessions (a publisher restarting): hold the last frame shown.
            held = FrameParams.of_vector(self.next_index, self.last_vector, self.last_segments)
            sample = Sample(self.next_index, math.nan, held, True, None, math.nan)
            self.next_index += 1
            return sample
        k = self.next_index
        s = self.stream_time(k)
        vector, concealed, newest = self.sample(s)
        self.next_index += 1
        self.last_vector = vector
        self.last_segments = self.segments_at(s)
        return Sample(k, s, FrameParams.of_vector(k, vector, self.last_segments), concealed, newest,
                      self.due_time(k))

    def segments_at(self, s: float) -> tuple:
        """The segments of the newest decoded frame at or before stream time ``s``."""
        at = [p for p in self.frames if p <= s + _EPS]
        return self.frames[max(at)][2] if at else ()

    def skip(self, n: int = 1) -> None:
        """Pass over the next ``n`` output frames without showing them (the display fell behind)."""
        if self.anchor is not None or self.last_vector is not None:
            self.next_index += max(int(n), 0)

    def sample(self, s: float) -> tuple[np.ndarray, bool, int | None]:
        """(vector at stream time s, concealed?, send time of the newest frame used)."""
        lo, hi = math.floor(s + _EPS), math.ceil(s - _EPS)
        known = self.frames
        if lo in known and hi in known:
            if lo == hi:
                vector, send, _ = known[lo]
                return vector, False, send
            concealed = False
        else:
            concealed = True
        support = max(1, int(getattr(self.interp, "support", 2)))
        window = self.keep
        before = sorted(p for p in known if s - window <= p <= s + _EPS)[-(support + 1):]
        after = sorted(p for p in known if s + _EPS < p <= s + window)[:support + 1]
        points = before + after
        if not points:
            return self.last_vector, True, None
        query = s
        if not after:
            # Nothing later has arrived: extrapolate a little, then hold.
            query = min(s, before[-1] + self.max_extrapolate)
        elif not before:
            query = max(s, after[0] - self.max_extrapolate)
        times = np.array(points, dtype=np.float64)
        values = np.stack([known[p][0] for p in points])
        vector = self.interp.interpolate(times, values, np.array([query]))[0]
        return vector, concealed, (None if concealed else known[hi][1])
