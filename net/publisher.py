"""The publisher: a bitstream sent in real time on a PUB socket, and its model served beside it.

    pub = Publisher(model_path, "tcp://127.0.0.1:*")      # binds PUB and the model service
    pub.run(source, loop=True, stop=event)                  # until the source ends or stop is set

    pub = Publisher(served_model(model, model_path), ...)   # serves the codec model instead

The model service serves one model file: the one given, or a ``ServedModel``
(net/models.py ``served_model``: a full model's codec model, which decodes its streams,
about a tenth of its size); a stream made with the full model is then sent naming the codec
model's id, the one thing in it that differs. The service binds beside the broadcast
(``model_service_bind``: the same interface, every interface for ``tcp://*:P``), or
at ``model_bind``.

A **source** is a stream header and an iterable of ``Packet`` (codec/bitstream.py)
with pts, frame count and send time: a stream file (``stream_source``), a
parameter file or corpus clip encoded here (``encoded_source``), a live encoder
over frames as they arrive (``live_source``), or video tracked live
(``tracked_video_source``: a file at its own rate, a capture device or a URL, from
net/sources.py). Packets are ready at their send time (``Packet.send_time`` frame
periods after the first, divided by ``speed``), a tracked source's as soon as they are
encoded (the source keeps the time), and go out in wire version 2 through a ``Batcher``
(net/batch.py): held back at most ``max_delay_ms`` (of stream time) to share a message,
a HEADER broadcast at the first intra packet and every ``HEADER_INTERVAL_S``, and the
current HEADER as the XPUB socket's welcome message, so a receiver joining at any moment
starts within one intra interval (spec/wire.md).

A tracked source keeps up with its video or says it did not: each frame has until
``max_delay_s`` after its capture (the frame budget, default ``MAX_DELAY_S``); its fit
stops there (``cut_short``), and a frame whose time is already up when the tracker gets
to it repeats the last parameters (``skipped``), so the delay from capture to send
stays bounded however slow the machine. ``LiveTracking`` counts both and the delays.
"""

from __future__ import annotations

import math
import secrets
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, replace
from fractions import Fraction
from pathlib import Path

import numpy as np
import zmq

from facecast.codec.bitstream import Decoder, Packet, StreamHeader, read_stream
from facecast.errors import BitstreamError, ModelError
from facecast.net.batch import Batcher
from facecast.corpus.reader import VIDEO_SUFFIXES   # re-exported: what serve takes for a video
from facecast.net.models import MODEL_SNDHWM, ServedModel, answer_request, model_service_bind
from facecast.net.sockets import MAX_REQUEST_FRAME, Curve, NetError, bind, configure

__all__ = ["MAX_DELAY_S", "VIDEO_SUFFIXES", "LiveTracking", "Publisher", "Source", "encoded_source",
           "live_source", "named_for", "stream_source", "tracked_video_source"]

# The frame budget: a tracked frame's fit ends at most this long after its capture.
MAX_DELAY_S = 0.1
# Capture-to-send delays kept for the percentiles: the last 10,000 frames (400 s at 25 fps).
LAG_WINDOW = 10_000


@dataclass
class Source:
    header: StreamHeader
    packets: Iterable[Packet]       # re-iterable for --loop (a list), or a live generator
    periods: int | None             # the length in frame periods (a loop's pts step); None: live
    name: str = ""
    kbps: float | None = None
    live: LiveTracking | None = None            # a tracked source: sent as encoded, measured
    on_close: Callable[[], None] | None = None  # releases a device, URL or file
    audio: object | None = None     # a net/audio.py AudioFeed: the sound, sent beside (spec/wire.md "Audio")

    def close(self) -> None:
        if self.on_close is not None:
            self.on_close()


def stream_source(path, model) -> Source:
    """A stream file; each packet decoded once here to learn its pts and frame count."""
    header, datas = read_stream(path)
    decoder = Decoder(header, model)       # refuses a stream for another model, naming both ids
    packets = []
    for k, data in enumerate(datas):
        try:
            frames = decoder.decode(data)
        except BitstreamError as exc:
            raise BitstreamError(f"{path}: packet {k}: {exc}") from None
        packets.append(Packet(data, data[0] & 0x7F, frames[0].pts, bool(data[0] >> 7), len(frames)))
    if not packets:
        raise BitstreamError(f"{path}: no packets to send")
    periods = packets[-1].pts + packets[-1].n_frames
    size = len(header.to_bytes()) + sum(len(p) for p in packets)
    return Source(header, packets, periods, Path(path).name,
                  round(8 * size * float(header.rate) / periods / 1000, 3))


def encoded_source(model, path, kbps: float, intra_seconds: float = 0.5,
                   frames_per_packet: int = 1, clip: str | None = None, two_pass: bool = False) -> Source:
    """A parameter file or corpus clip, encoded at ``kbps``.

    One-pass by default, planned from the model alone as a live encoder is (under a
    second); ``two_pass`` plans from the input itself, closer to the rate, but takes
    tens of seconds before the first packet (``facecast encode`` then ``serve`` the
    stream file is the same and can be done ahead).
    """
    from facecast.codec.encoder import encode_all
    from facecast.codec.ratecontrol import plan_stream, plan_two_pass
    from facecast.model.clips import input_params

    seq, name, _clip = input_params(model, Path(path), clip)
    rate, periods = seq.rate, seq.n_periods
    from facecast.model.segments import owns_pixels

    if owns_pixels(model):
        # Encoded here the segments are sent closed, which an owned mouth cannot afford.
        raise ModelError(f"{path}: this model's segments own the mouth, and serve does not code "
                         "segment weights; `facecast encode` the clip first and serve the stream file")
    if two_pass:
        settings, schedule = plan_two_pass(model, kbps, seq, rate, intra_seconds=intra_seconds,
                                           frames_per_packet=frames_per_packet)
    else:
        settings, schedule = plan_stream(model, kbps, rate, intra_seconds=intra_seconds,
                                         frames_per_packet=frames_per_packet), {}
    encoder, packets = encode_all(settings, seq.frames(), schedule)
    size = encoder.header_bytes + sum(len(p) for p in packets)
    return Source(settings.header, packets, periods, name,
                  round(8 * size * float(rate) / periods / 1000, 3))


def live_source(model, frames: Iterable, kbps: float, rate: Fraction, intra_seconds: float = 0.5,
                frames_per_packet: int = 1, name: str = "live") -> Source:
    """Frames (FrameParams) as they arrive, e.g. from a tracker, encoded one-pass as they come.

    The hook for ``facecast serve MODEL VIDEO``: a tracker yields FrameParams at the
    video's pace and each packet is sent as soon as the encoder completes it.
    """
    from facecast.codec.encoder import Encoder
    from facecast.codec.ratecontrol import plan_stream

    settings = plan_stream(model, kbps, rate, intra_seconds=intra_seconds,
                           frames_per_packet=frames_per_packet)

    def packets() -> Iterator[Packet]:
        encoder = Encoder(settings)
        for frame in frames:
            yield from encoder.encode(frame)
        yield from encoder.encode(None)

    return Source(settings.header, packets(), None, name, kbps)


class LiveTracking:
    """What a tracked live source did: frames fitted, cut short at their deadline, skipped
    (no time left: the last parameters repeated), dropped (the capture queue was full),
    lost (poor fit), and each frame's delay from capture to the send of its packet."""

    def __init__(self, fitting: str = "", blas: str = ""):
        self.fitting, self.blas = fitting, blas     # where the tracker's matrices came from
        self.frames = self.fitted = self.cut_short = self.skipped = self.dropped = self.lost = 0
        self.lags: deque[float] = deque(maxlen=LAG_WINDOW)
        self.lag_max = 0.0
        self._captured: deque[tuple[int, float]] = deque()     # (pts, capture time), not yet sent

    def captured(self, pts: int, when: float) -> None:
        if self.frames == 0:
            self.first_capture = (pts, when)    # the capture clock, which the sound follows
        self.frames += 1
        self._captured.append((pts, when))

    def sent(self, packet: Packet, now: float) -> None:
        last = packet.pts + packet.n_frames
        while self._captured and self._captured[0][0] < last:
            pts, when = self._captured.popleft()
            if pts >= packet.pts:             # older ones were never sent (dropped by the encoder)
                self.lags.append(now - when)
                self.lag_max = max(self.lag_max, now - when)

    def report(self) -> dict:
        lags = np.array(self.lags) * 1000 if self.lags else np.zeros(1)
        late = self.cut_short + self.skipped
        return {"frames": self.frames, "fitted": self.fitted, "fits_cut_short": self.cut_short,
                "fits_skipped": self.skipped, "frames_dropped": self.dropped,
                "frames_lost": self.lost,
                "late_share": round(late / self.frames, 4) if self.frames else 0.0,
                "lag_ms_p50": round(float(np.percentile(lags, 50)), 2),
                "lag_ms_p99": round(float(np.percentile(lags, 99)), 2),
                "lag_ms_max": round(self.lag_max * 1000, 2),
                "fitting": self.fitting, "blas": self.blas}


def tracked_video_source(model, model_path, path, kbps: float, intra_seconds: float,
                         frames_per_packet: int, *, loop: bool = False, speed: float = 1.0,
                         max_delay_s: float = MAX_DELAY_S, stop: threading.Event | None = None,
                         threads: int | None = 1) -> Source:
    """Video tracked live, encoded one-pass and sent as the tracker goes.

    ``path``: a video file (played at its own rate, ``speed`` times faster; ``loop``:
    again and again, pts continuing), a capture device ``/dev/videoN`` or a URL
    (net/sources.py), or an open ``VideoSource``. ``max_delay_s`` is the frame budget
    (module doc). ``threads`` caps the BLAS pools while the matrices are built and
    while the source runs (``track.precompute.blas_threads``; None: as they are).
    The tracker's matrices are read from beside the model, or computed and kept there.
    """
    from facecast.net.sources import Capture, VideoSource, open_source
    from facecast.track.appearance import fitting_appearance
    from facecast.track.detect import detect_faces
    from facecast.track.precompute import blas_state, blas_threads, fitting_model_for
    from facecast.track.tracker import Tracker

    video = path if isinstance(path, VideoSource) else open_source(str(path), loop, speed)
    try:
        with blas_threads(threads):
            appearance, _ = fitting_appearance(model, model_path, None)
            fitting, where = fitting_model_for(model, model_path, appearance)
            blas = blas_state()
    except BaseException:
        video.close()
        raise
    tracker = Tracker(model, fitting)
    detect_faces(np.zeros((48, 48), np.uint8))   # the detector's cascade read now, not on frame 0
    live = LiveTracking(where, blas)
    budget = float(max_delay_s)

    started = []

    def frames() -> Iterator:
        started.append(True)
        with blas_threads(threads), Capture(video, stop) as capture:
            for captured in capture:
                left = captured.time + budget - time.monotonic()
                if left <= 0 and live.fitted:
                    result = tracker.skip()                 # no time left: repeat, flagged
                    live.skipped += 1
                else:                                       # the first frame is always fitted
                    result = tracker.track(captured.image, deadline=time.perf_counter() + left)
                    live.fitted += 1
                    live.cut_short += result.cut_short
                    live.lost += result.lost
                live.dropped = capture.dropped
                live.captured(captured.index, captured.time)
                # pts: the frame's index in the source (a dropped frame leaves a gap)
                yield replace(result.frame, pts=captured.index)

    tracked = frames()

    def close() -> None:
        tracked.close()             # ends the capture thread, which closes the video
        if not started:
            video.close()

    source = live_source(model, tracked, kbps, video.rate, intra_seconds, frames_per_packet,
                         video.name)
    source.live, source.on_close = live, close
    return source


def named_for(source: Source, model_id: str) -> Source:
    """``source`` sent naming ``model_id``: a stream of a full model is a stream of its codec
    model (same combined variances, no segments), but for the model id in its header."""
    return replace(source, header=replace(source.header, model_id=model_id))


class Publisher:
    """An XPUB socket for the broadcast and a ROUTER socket serving the model file.

    ``model``: the model file's path, or a ``ServedModel`` (a codec model standing in for
    the full model the sources are made with; their streams are sent naming it).
    ``model_bind``: where the model service binds (default ``model_service_bind``: beside
    the broadcast, a free port). ``max_delay_ms``: how long a packet may wait to share a
    message (spec/wire.md, "Aggregation"; 0, the default here, one message a packet;
    ``facecast serve`` 120)."""

    def __init__(self, model, bind_endpoint: str, curve: Curve | None = None,
                 model_bind: str | None = None, ctx: zmq.Context | None = None,
                 session: int | None = None, max_delay_ms: int = 0):
        self.served = model if isinstance(model, ServedModel) else ServedModel.of_file(model)
        self.model_bytes = self.served.data
        self.model_id = self.served.model_id
        self.ctx = ctx or zmq.Context.instance()
        # XPUB for its welcome message; what subscribers send it is at most a request's size.
        self.pub = configure(self.ctx.socket(zmq.XPUB), curve, server=True, max_frame=MAX_REQUEST_FRAME)
        self.pub.setsockopt(zmq.SNDHWM, 10000)
        self.endpoint = bind(self.pub, bind_endpoint)
        self.models = configure(self.ctx.socket(zmq.ROUTER), curve, server=True,
                                max_frame=MAX_REQUEST_FRAME)
        # Before any peer connects (the option applies to pipes made after it): a peer that
        # asks and never reads has at most MODEL_SNDHWM replies queued.
        self.models.setsockopt(zmq.SNDHWM, MODEL_SNDHWM)
        if model_bind is None:
            model_bind = model_service_bind(self.endpoint)
        self.model_endpoint = self._bind_model_service(model_bind) if model_bind else None
        self.model_port = int(self.model_endpoint.rsplit(":", 1)[1]) if self.model_endpoint and \
            self.model_endpoint.startswith("tcp://") else 0
        self.session = secrets.randbits(32) if session is None else session
        self.batcher = Batcher(self.session, max_delay_ms)
        self._welcome: bytes | None = None
        self.stats = {"packets": 0, "headers": 0, "bytes": 0, "model_requests": 0, "late_s_max": 0.0,
                      "messages": 0, "wire_bytes": 0}
        self.stop_event = None          # a threading.Event: waits end within 100 ms of it
        self._audio = self._audio_origin = None     # the sound being sent (run), and its clock's origin
        # A web server (web/server.py; `serve --websocket`): every message sent and the welcome
        # go to it too, unchanged (``forward``/``set_welcome`` never wait). None: no web.
        self.web = None

    def _bind_model_service(self, endpoint: str) -> str:
        """Bind the model service; an error names --model-bind (and closes both sockets)."""
        try:
            self.models.bind(endpoint)
        except zmq.ZMQError as exc:
            self.close()
            raise NetError(f"--model-bind {endpoint}: cannot bind: {exc}") from None
        return self.models.getsockopt_string(zmq.LAST_ENDPOINT)

    def _lookup(self, model_id: str):
        return self.model_bytes if model_id == self.model_id else None

    def serve_models(self, timeout_s: float) -> None:
        """Answer model requests for up to ``timeout_s`` seconds (the pause between packets)."""
        deadline = time.monotonic() + max(timeout_s, 0.0)
        while True:
            if self.stop_event is not None and self.stop_event.is_set():
                return
            left = deadline - time.monotonic()
            # In slices of 100 ms, so a wait of any length (a warm-up, a stream file whose
            # send times jump) ends soon after a stop.
            if not self.models.poll(max(0, int(min(left, 0.1) * 1000))):
                if left <= 0:
                    return
                continue
            frames = self.models.recv_multipart()
            if len(frames) >= 3 and frames[1] == b"":       # REQ peer: identity, delimiter, body
                reply = answer_request(frames[2:], self._lookup)
                self.models.send_multipart(frames[:2] + reply)
                self.stats["model_requests"] += 1
            if time.monotonic() >= deadline:
                return

    def _serve_models_until(self, done: threading.Event) -> None:
        """The model service in a thread of its own (the only user of the ROUTER socket
        meanwhile), for a tracked source: its sending loop waits on the video, and a
        receiver's chunked fetch (one request at a time) would wait a frame per chunk."""
        while not done.is_set():
            self.serve_models(0.1)
            if self.stop_event is not None and self.stop_event.is_set():
                return

    def _send(self, messages: list[list[bytes]]) -> None:
        """Messages from the batcher, after its welcome (the HEADER a new subscriber gets
        first) if that changed; and the subscriptions the XPUB hands up, read and dropped."""
        if self.batcher.welcome is not self._welcome:
            self._welcome = self.batcher.welcome
            self.pub.setsockopt(zmq.XPUB_WELCOME_MSG, self._welcome)
            if self.web is not None:
                self.web.set_welcome(self._welcome)
        for message in messages:
            self.pub.send_multipart(message)
            if self.web is not None:
                self.web.forward(message)
            self.stats["messages"] += 1
            self.stats["wire_bytes"] += sum(len(f) for f in message)
        for _ in range(1000):                   # MAX_SUBSCRIPTIONS_PER_PASS (spec/wire.md)
            try:
                self.pub.recv(zmq.NOBLOCK)
            except zmq.Again:
                break

    def send_header(self, source: Source, now: float) -> None:
        """Before every intra packet: the batcher broadcasts a HEADER when one is due."""
        info = {"model_port": self.model_port, "model_bytes": len(self.model_bytes),
                "source": source.name[:64]}
        if source.kbps is not None:
            info["kbps"] = float(source.kbps)
        if source.audio is not None:
            info.update(source.audio.info())
        self._send(self.batcher.header(source.header.to_bytes(), info, now))
        self.stats["headers"] = self.batcher.stats["headers"]

    def send_packet(self, packet: Packet, pts_offset: int, now: float, next_at: float | None = None) -> None:
        self._send(self.batcher.packet(bytes(packet), packet.intra, pts_offset, now, next_at))
        self.stats["packets"] += 1
        self.stats["bytes"] += len(packet)

    def _wait_until(self, due: float, clock, speed: float, stop: threading.Event) -> None:
        """Serve models until ``due`` (on ``clock``, stream seconds), sending the pending
        batch at its deadline on the way."""
        while not stop.is_set():
            now = clock()
            next_audio = self._send_audio(now)
            if self.batcher.deadline() <= now:
                self._send(self.batcher.flush(now))
                continue
            if now >= due:
                return
            self.serve_models((min(due, self.batcher.deadline(), next_audio) - now) / speed)

    def _send_audio(self, now: float) -> float:
        """Send the sound's packets complete by ``now`` (the batcher's clock, stream
        seconds); when the next one will be (infinity: no sound, or none before the origin)."""
        feed, origin = self._audio, self._audio_origin
        if feed is None or origin is None:
            return math.inf
        while True:
            ready = feed.next_ready_s()
            if ready is None:
                self._audio = None
                return math.inf
            if origin + ready > now:
                return origin + ready
            for pts, data in feed.take(ready):
                self._send(self.batcher.audio(pts, data, now))

    def run(self, source: Source, loop: bool = False, speed: float = 1.0,
            stop: threading.Event | None = None, warmup_s: float = 0.0) -> dict:
        """Send ``source`` in real time (``speed`` times faster); returns the counts sent."""
        if self.served.stands_for is not None and source.header.model_id == self.served.stands_for:
            source = named_for(source, self.model_id)
        if source.header.model_id != self.model_id:
            raise NetError(f"the stream is for model {source.header.model_id}, the publisher "
                           f"serves model {self.model_id}")
        stop = stop or threading.Event()
        fps = float(source.header.rate)
        self.serve_models(warmup_s)
        start = time.monotonic()
        service_done, service = threading.Event(), None
        if source.live is not None:
            service = threading.Thread(target=self._serve_models_until, args=(service_done,),
                                       name="facecast-model-service", daemon=True)
            service.start()
        try:
            self._send_all(source, loop, speed, stop, fps, start)
        finally:
            if service is not None:
                service_done.set()
                service.join()
        stats = dict(self.stats)
        if source.live is not None:
            stats["tracking"] = source.live.report()
        return stats

    def _send_all(self, source: Source, loop: bool, speed: float, stop: threading.Event,
                  fps: float, start: float) -> None:
        # The batcher's clock runs in stream seconds (``speed`` times real time), so that
        # max_delay_ms is the same share of the stream at any speed.
        def clock() -> float:
            return time.monotonic() * speed
        pts_offset, first_pts = 0, None
        # The sound: its time 0 is video pts 0, on the clock the packets are paced by
        # (``_audio_origin``, set at the first packet: the start, or the first capture).
        self._audio, self._audio_origin = source.audio, None
        while not stop.is_set():
            sent_any = False
            for packet in source.packets:
                if stop.is_set():
                    break
                if first_pts is None:
                    first_pts = packet.pts
                    if source.live is None:
                        self._audio_origin = start * speed - first_pts / fps
                    else:
                        pts0, when0 = getattr(source.live, "first_capture", (packet.pts, time.monotonic()))
                        self._audio_origin = when0 * speed - pts0 / fps
                next_at = None
                if source.live is not None:
                    self._send_audio(clock())
                if source.live is None:
                    due = start + (packet.send_time + pts_offset - first_pts) / fps / speed
                    # Paced by the clock; a live source slower than real time is sent as it comes.
                    self._wait_until(due * speed, clock, speed, stop)
                    self.stats["late_s_max"] = max(self.stats["late_s_max"], time.monotonic() - due)
                else:
                    # A tracked source, paced by its video: sent as soon as encoded; its next
                    # packet comes a packet's frames later, so a batch that cannot wait for it goes now.
                    self._send(self.batcher.flush(clock()) if self.batcher.deadline() <= clock() else [])
                    next_at = clock() + packet.n_frames / fps
                if packet.intra:
                    self.send_header(source, clock())
                self.send_packet(packet, pts_offset, clock(), next_at)
                last_end = packet.pts + packet.n_frames + pts_offset     # the video's end so far (the sound's too)
                if source.live is not None:
                    source.live.sent(packet, time.monotonic())
                sent_any = True
            if not loop or source.periods is None or not sent_any:
                break
            pts_offset += source.periods
        if not stop.is_set():
            if self._audio is not None and self._audio_origin is not None:
                # The sound to the end of the last frame (and the encoder's tail, a packet
                # more): sent when due.
                from facecast.net.audio import FRAME_SAMPLES, SAMPLE_RATE
                video_end = last_end / fps        # on the sound's clock: origin + pts / fps
                self._wait_until(self._audio_origin + video_end + 2 * FRAME_SAMPLES / SAMPLE_RATE,
                                 clock, speed, stop)
            self._send(self.batcher.end(clock()))
        if source.audio is not None:
            self.stats.update(self.batcher.audio_stats)

    def close(self) -> None:
        self.pub.close(0)
        self.models.close(0)
