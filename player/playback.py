"""The player: subscribe, decode, and render the face at display time.

    from facecast.player.sinks import open_output
    player = Player("tcp://127.0.0.1:5555", interp="cubic", sinks=[open_output("mp4", "out.mp4")])
    result = player.run(frames=250)        # the summary ``facecast play --json`` prints

One thread does it all, in a loop: wait on the SUB socket until the next output
frame is due, hand every message to the Receiver (facecast/net/receiver.py),
put decoded frames in the Timeline (player/timeline.py: the jitter buffer and
display clock, with the interpolation plugin), and render each due frame with
the stream's model into the sinks, the opened output plugins (player/sinks.py),
each handed an ``OutputFrame``: the image and its display time. The model is the
one given (a stream for any other is refused), else the cache's, else fetched
from the model service.
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np
import zmq

from facecast.net import wire
from facecast.net.models import ModelCache, fetch_model
from facecast.net.receiver import ForeignModelError, LossModel, Receiver
from facecast.net.sockets import MAX_BROADCAST_FRAME, Curve, configure, connect, endpoint_host
from facecast.params import FrameParams
from facecast.player.renderers import padded_c
from facecast.player.timeline import Timeline
from facecast.plugins.outputs import OutputFrame

__all__ = ["Player", "percentile"]


def percentile(values, q: float) -> float | None:
    return round(float(np.percentile(values, q)), 3) if len(values) else None


class Player:
    """See the module docstring. ``speed`` > 1 runs the display clock faster (tests)."""

    def __init__(self, connect_endpoint: str, model_path: str | None = None, cache_dir=None,
                 interp: str = "linear", jitter_frames: int = 3, out_fps: float | None = None,
                 size: tuple[int, int] | None = None, curve: Curve | None = None,
                 model_endpoint: str | None = None, loss: LossModel | None = None, speed: float = 1.0,
                 sinks=(), render: bool = True, ctx: zmq.Context | None = None,
                 log=None, max_extrapolate: float = 2.0, skip_late: float | None = 1.0,
                 resubscribe_s: float = 2.0, renderer: str = "model"):
        from facecast.player.renderers import renderers
        from facecast.plugins.interpolation import interpolators
        self.interp = interpolators.get(interp)             # PluginError lists the known names
        self.renderer = renderers.get(renderer)
        self.endpoint = connect_endpoint
        self.model_path = model_path
        self.cache = ModelCache(cache_dir)
        self.curve = curve
        self.model_endpoint = model_endpoint
        self.speed = float(speed)
        self.jitter_frames = jitter_frames
        self.out_fps = out_fps
        self.size = size
        self.sinks = list(sinks)
        self.render_frames = render
        # A frame due more than this many frame periods ago is skipped, not shown late (a
        # live display catches up; None shows every frame however late, as tests want).
        self.skip_late = skip_late
        self.skipped = 0
        # Silence this long (real seconds) reopens the SUB socket: libzmq does not reconnect
        # after dropping a peer for an oversized frame (MAXMSGSIZE), nor tells us it did.
        self.resubscribe_s = resubscribe_s
        self.resubscribed = 0
        self.ctx = ctx or zmq.Context.instance()
        self.log = log or (lambda text: print(f"facecast: {text}", file=sys.stderr))
        self._held = None
        self._models: dict[str, object] = {}
        self.receiver = Receiver(self._model_for, loss)
        self.timeline = Timeline(self.interp, 25.0, out_fps, jitter_frames, max_extrapolate)
        self.fetched_model: str | None = None
        self._background = None
        self._shift = np.zeros(2)
        self.latencies_ms: list[float] = []
        self.network_ms: list[float] = []
        self.lateness_ms: list[float] = []
        self.concealed = 0
        self.rendered = 0
        self.first_frame_s = None
        self.first_decoded_s = None
        self.first_message_s = None
        self.session_first_s: list[float] = []   # when each session's first frame decoded (s from start)
        self.session_first_wall: list[float] = []    # the same, as Unix time (to compare across processes)
        self._sessions_seen: set[int] = set()
        self.last_frame: np.ndarray | None = None
        self.samples = []      # (index, stream_time, concealed) of every output frame, for tests
        self.keep_frames = False
        self.shown: list[FrameParams] = []   # every output frame's parameters, if keep_frames

    # ------------------------------------------------------------ the model

    def _model_for(self, header, info: dict):
        from facecast.model.modelio import load_model
        model_id = header.model_id
        if self.model_path is not None:
            if self._held is None:
                self._held = load_model(self.model_path)
                self._warm(self._held)
            if self._held.model_id != model_id:
                raise ForeignModelError(
                    f"{self.endpoint}: the stream is for model {model_id}, but --model "
                    f"{self.model_path} is model {self._held.model_id}; refusing the stream "
                    "(play without --model to fetch the stream's own model)")
            return self._held
        if model_id in self._models:
            return self._models[model_id]
        path = self.cache.path(model_id)
        if not self.cache.has(model_id):
            endpoint = self.model_endpoint
            if endpoint is None:
                port = info.get("model_port", 0)
                if not port:
                    raise ForeignModelError(f"{self.endpoint}: the stream needs model {model_id}, "
                                            f"which is not in {self.cache.folder}, and the publisher "
                                            "offers no model service")
                endpoint = f"tcp://{endpoint_host(self.endpoint)}:{port}"
            self.log(f"fetching model {model_id} from {endpoint} into {self.cache.folder}")
            path = fetch_model(self.ctx, endpoint, model_id, self.cache, self.curve)
            self.fetched_model = model_id
        model = load_model(path)
        if model.model_id != model_id:        # load_model checks the hash; this the name
            raise ForeignModelError(f"{path}: is model {model.model_id}, not {model_id}")
        self._warm(model)
        self._models[model_id] = model
        return model

    def _warm(self, model) -> None:
        """Build the renderer's matrices now, before the display clock starts, not at frame 1."""
        if self.render_frames:
            self.renderer.prepare(model)

    # ------------------------------------------------------------ rendering

    def _canvas(self, model, frame: FrameParams) -> None:
        renderer = model.renderer
        if self.size is not None:
            w, h = self.size
            self._background = np.full((h, w, 3), 128, np.uint8)
            return
        # A crop around the first face, half its size again on every side, even-sized.
        lm = renderer.landmarks(frame.pose, padded_c(model, frame.c))
        lo, hi = lm.min(axis=0), lm.max(axis=0)
        pad = 0.5 * (hi - lo)
        lo, hi = np.floor(lo - pad), np.ceil(hi + pad)
        w, h = (int(v) + int(v) % 2 for v in (hi - lo))
        self._background = np.full((h, w, 3), 128, np.uint8)
        self._shift = -lo

    def _render(self, frame: FrameParams) -> np.ndarray | None:
        model = self.receiver.model
        if model is None:
            return self.last_frame
        if self._background is None:
            self._canvas(model, frame)
        pose = np.array(frame.pose, dtype=np.float64)
        pose[2:] += self._shift            # into the canvas cropped around the first face
        moved = FrameParams(frame.pts, pose, frame.c, frame.segments)
        return self.renderer.render(model, moved, self._background)

    # ------------------------------------------------------------ state

    def state(self) -> dict:
        r = self.receiver
        header = r.header
        seconds = (self.rendered / self.timeline.out_fps) if self.rendered else 0
        return {
            "model": header.model_id if header else None,
            "state": ("playing" if self.rendered and not r.ended else
                      "ended" if r.ended else "waiting for the stream"),
            "frames": self.rendered,
            "fps": self.timeline.out_fps,
            "kbps": r.info.get("kbps"),
            "received_kbps": round(8 * r.stats["packet_bytes"] / seconds / 1000, 3) if seconds else None,
            "lost_packets": r.stats["lost_packets"],
            "concealed_frames": self.concealed,
            "malformed": r.stats["malformed"],
            "latency_ms_p50": percentile(self.latencies_ms[-250:], 50),
            "latency_ms_p99": percentile(self.latencies_ms[-250:], 99),
            "interp": self.interp.name,
        }

    def summary(self) -> dict:
        r = self.receiver
        out = {
            "frames": self.rendered,
            "first_frame_s": None if self.first_frame_s is None else round(self.first_frame_s, 4),
            "first_decoded_s": None if self.first_decoded_s is None else round(self.first_decoded_s, 4),
            "lost_packets": r.stats["lost_packets"],
            "concealed_frames": self.concealed,
            "latency_ms_p50": percentile(self.latencies_ms, 50),
            "latency_ms_p99": percentile(self.latencies_ms, 99),
            "network_ms_p50": percentile(self.network_ms, 50),
            "network_ms_p99": percentile(self.network_ms, 99),
            "sync_error_ms_p99": percentile(self.lateness_ms, 99),
            "sync_error_ms_max": round(max(self.lateness_ms), 3) if self.lateness_ms else None,
            "model_id": r.header.model_id if r.header else None,
            "model_fetched": self.fetched_model is not None,
            "interp": self.interp.name,
            "fps": self.timeline.out_fps,
            "jitter_frames": self.jitter_frames,
            "session_first_s": self.session_first_s,
            "session_first_wall": self.session_first_wall,
            "first_message_s": self.first_message_s,
            "reanchored": self.timeline.reanchored,
            "skipped_frames": self.skipped,
            "resubscribed": self.resubscribed,
        }
        out.update({k: v for k, v in r.stats.items() if k not in out})
        return out

    # ------------------------------------------------------------ the loop

    def feed(self, frames: list[bytes], arrival: float, start: float) -> None:
        """One message into the receiver and the timeline (arrival on the player's clock)."""
        header_before = self.receiver.header
        if self.first_message_s is None:
            self.first_message_s = round((arrival - start) / self.speed, 4)
        for got in self.receiver.handle(frames, arrival):
            if self.first_decoded_s is None:
                self.first_decoded_s = (arrival - start) / self.speed
            if got.session not in self._sessions_seen:
                self._sessions_seen.add(got.session)
                self.session_first_s.append(round((arrival - start) / self.speed, 4))
                self.session_first_wall.append(round(time.time(), 4))
            self.timeline.add(got.session, got.frame, got.send_us, arrival)
            self.network_ms.append(time.time_ns() / 1e6 - got.send_us / 1e3)
        if self.receiver.header is not header_before and self.receiver.header is not None:
            self.timeline.set_rate(float(self.receiver.header.rate), self.out_fps, self.jitter_frames)

    def emit(self, start: float, now: float) -> None:
        """Render one output frame (the next one) into the sinks."""
        sample = self.timeline.pop()
        frame = self._render(sample.frame) if self.render_frames else None
        wall_us = time.time_ns() / 1e3
        if sample.concealed:
            self.concealed += 1
        elif sample.newest_send_us is not None:
            self.latencies_ms.append((wall_us - sample.newest_send_us) / 1e3)
        if not math.isnan(sample.due):
            self.lateness_ms.append(abs(now - sample.due) / self.speed * 1e3)
        if self.first_frame_s is None:
            self.first_frame_s = (now - start) / self.speed
            header = self.receiver.header
            self.log(f"playing: first frame after {self.first_frame_s:.3f} s, model "
                     f"{header.model_id if header else '?'}")
        self.rendered += 1
        self.samples.append((sample.index, sample.stream_time, sample.concealed))
        if self.keep_frames:
            self.shown.append(sample.frame)
        if frame is not None:
            self.last_frame = frame
            if self.sinks:
                fps = self.timeline.out_fps
                shown = OutputFrame(frame, sample.index / fps, sample.index, fps, sample.concealed,
                                    sample.stream_time, self.state, sample.frame)
                for sink in self.sinks:
                    sink.write(shown)

    def _subscribe(self) -> zmq.Socket:
        sub = configure(self.ctx.socket(zmq.SUB), self.curve, server=False, max_frame=MAX_BROADCAST_FRAME)
        sub.setsockopt(zmq.RCVHWM, 10000)
        sub.setsockopt(zmq.SUBSCRIBE, wire.TOPIC)
        connect(sub, self.endpoint)
        return sub

    def _clock(self) -> float:
        return time.monotonic() * self.speed

    def run(self, frames: int | None = None, timeout_s: float | None = None, stop=None) -> dict:
        """Play until ``frames`` frames, the stream's END (played out), ``timeout_s`` or ``stop``."""
        if self.model_path is not None and self._held is None:
            # The model the receiver holds is ready before it subscribes: joining costs
            # only the wait for the next HEADER and intra packet.
            from facecast.model.modelio import load_model
            self._held = load_model(self.model_path)
            self._warm(self._held)
        sub = self._subscribe()
        last_message = time.monotonic()
        start = self._clock()
        real_start = time.monotonic()
        last_due = None
        try:
            while True:
                if stop is not None and stop.is_set():
                    break
                if timeout_s is not None and time.monotonic() - real_start > timeout_s:
                    break
                due = self.timeline.due_time()
                if due is None and self.timeline.last_vector is not None and last_due is not None:
                    due = last_due + 1.0 / self.timeline.out_fps       # holding between sessions
                now = self._clock()
                wait = 0.05 if due is None else min(0.05, max(0.0, (due - now) / self.speed))
                if sub.poll(int(wait * 1000)):
                    last_message = time.monotonic()
                    while True:
                        try:
                            msg = sub.recv_multipart(zmq.NOBLOCK, copy=True)
                        except zmq.Again:
                            break
                        self.feed(msg, self._clock(), start)
                elif time.monotonic() - last_message > self.resubscribe_s:
                    sub.close(0)
                    sub = self._subscribe()
                    self.resubscribed += 1
                    last_message = time.monotonic()
                now = self._clock()
                due = self.timeline.due_time()
                if due is None and self.timeline.last_vector is not None and last_due is not None:
                    due = last_due + 1.0 / self.timeline.out_fps
                while due is not None and due <= now:
                    now = self._clock()
                    if self.skip_late is not None and self.rendered and \
                            now - due > self.skip_late / self.timeline.out_fps:
                        self.timeline.skip()
                        self.skipped += 1
                    else:
                        self.emit(start, now)
                    last_due = due
                    if frames is not None and self.rendered >= frames:
                        return self.summary()
                    due = self.timeline.due_time()
                    if due is None:
                        due = last_due + 1.0 / self.timeline.out_fps
                if self.receiver.ended and self.timeline.anchor is not None and \
                        self.timeline.last_pts is not None and \
                        self.timeline._stream_time(self.timeline.next_index) > self.timeline.last_pts:
                    break
            return self.summary()
        finally:
            sub.close(0)
