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

Against a hostile stream (spec/wire.md, "Limits"; every counter is in the summary):

* a model not yet held is fetched and loaded in a thread (``_ModelJob``): the HEADER
  naming it is dropped (``model_pending``) and handed to the receiver again once the
  model is ready; meanwhile the loop goes on checking ``stop`` and the timeout and
  showing frames, and leaves the SUB socket unread (so the packets after that
  HEADER still decode) for at most ``MODEL_WAIT_S``. A model file whose hash is
  right but which does not load is deleted from the cache and its id remembered:
  it is never fetched or parsed again in this run (``bad_models``; HEADERs naming
  it are dropped, ``bad_model_headers``). A model service that sends a chunk
  shorter than asked before the end of the file is refused (spec/wire.md).
* the canvas, cropped around the first face, is at most ``MAX_CANVAS_PIXELS``
  pixels and ``MAX_CANVAS_SIDE`` a side: a larger crop (a pose scaled 400x) is
  clamped around its centre (``clamped_canvas``); a frame whose face is not finite or
  lies beyond ``MAX_COORD`` pixels of the canvas is not drawn, the last image is
  shown again (``absurd_poses``);
* a stream whose frame rate is outside ``MIN_RATE``..``MAX_RATE`` fps is unfit for
  display (``unfit_headers``);
* the display catches up by skipping in one step, and every loop that waits or
  emits checks ``stop`` and ``timeout_s``: a pts jump (bounded by the timeline's
  ``MAX_PTS_GAP``, ``reanchored_gaps``) costs no more than its frames.

The wire (spec/wire.md): the player reads versions 1 and 2. A version-2 publisher holds
packets back up to ``max_delay_ms`` (its info map says how long, at most
``wire.MAX_DELAY_MS``) to send several in one message, so the jitter buffer is that
much longer: ``--jitter`` frames plus the aggregation delay in frames. Latency is
measured from each frame's own time at the publisher (``Received.ready_us``), so it
includes that wait. ``wire_kbps`` counts every byte of every ZeroMQ frame received
(envelopes, headers, malformed messages), ``received_kbps`` the bitstream packets' bytes,
both per second from the first message received to the last (``_rates``). A HEADER dropped because its model could not be fetched is
handed to the receiver again after ``MODEL_RETRY_S`` (a version-2 publisher broadcasts
its HEADER only every few seconds).
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections import OrderedDict, deque

import numpy as np
import zmq
from facecast.net import wire
from facecast.net.models import CHUNK_BYTES, ModelCache, ModelFetchError, fetch_model
from facecast.net.receiver import (
    ForeignModelError,
    LossModel,
    ModelPendingError,
    Receiver,
)
from facecast.net.sockets import (
    MAX_BROADCAST_FRAME,
    Curve,
    configure,
    connect,
    endpoint_host,
)
from facecast.model.plate import plate_of
from facecast.player.renderers import padded_c
from facecast.player.timeline import Timeline
from facecast.plugins.outputs import OutputFrame

from facecast.errors import FacecastError
from facecast.params import FrameParams

__all__ = [
    "MAX_BAD_MODELS",
    "MAX_CANVAS_PIXELS",
    "MAX_CANVAS_SIDE",
    "MAX_COORD",
    "MAX_MODELS_HELD",
    "MAX_RATE",
    "MAX_SAMPLES",
    "MAX_SESSIONS",
    "MIN_RATE",
    "MODEL_RETRY_S",
    "MODEL_WAIT_S",
    "RCVHWM",
    "Player",
    "percentile",
]

MAX_CANVAS_PIXELS = 1 << 21      # 2,097,152 pixels (1920x1080 fits): the largest canvas a pose may ask for
MAX_CANVAS_SIDE = 4096           # pixels, either side (as --size)
MAX_COORD = float(1 << 26)       # a landmark further from the canvas (pixels) is absurd: not drawn
MIN_RATE, MAX_RATE = 1.0, 240.0  # frame rates (fps) the player shows (as --fps)
MODEL_WAIT_S = 10.0              # seconds the SUB socket is left unread while a model is fetched
MODEL_RETRY_S = 1.0              # a HEADER whose model fetch failed is tried again after this
MAX_MODELS_HELD = 2              # models kept loaded (the newest used)
MAX_BAD_MODELS = 1024            # model ids remembered as bad
RCVHWM = 1000                    # messages queued in the SUB socket (then libzmq drops)
# Latencies, sync errors and output samples kept (the newest): 10 minutes at 25 fps. At
# 100,000 the 30-min soak saw the player grow 20 MB/h until they filled (about 67 minutes).
MAX_SAMPLES = 15_000
MAX_SESSIONS = 1000              # sessions whose first frame's time is kept
LOG_INTERVAL_S = 1.0             # at most one model error logged a second (all are counted)
MAX_AUDIO_PENDING = 512          # audio packets presented whose video frames are not yet shown
MAX_EMITTED = 256                # output frames whose presentation time is kept (10 s at 25 fps)
# An audio packet this late for its time is passed over (silence, counted in audio_late), not
# played out of step with the face: the display's catch-up (a frame arriving early moves the
# clock earlier, the frames now due are skipped) makes the sound of the skipped time late too.
AUDIO_MAX_LATE_S = 0.06
AUDIO_LEAD_S = 0.1               # sound is handed to the outputs this long before it is due
VIDEO_LAG_FRAMES = 50            # output frames whose lateness sets the sound's lip-sync delay (2 s)
MAX_VIDEO_LAG_S = 0.2            # the most that delay may be (a stalled display is not followed further)


class _BadModelError(FacecastError, LookupError):
    """A HEADER names a model that was fetched (its hash right) but does not load."""


class _Cancelled(ModelFetchError):
    """The player stopped while a model was being fetched."""


class _ModelJob:
    """Fetch (if the cache lacks it), load and warm one model, in a daemon thread."""

    def __init__(self, player: Player, model_id: str, endpoint: str | None):
        self.model_id, self.endpoint = model_id, endpoint
        self.done, self.cancel = threading.Event(), threading.Event()
        self.model = None
        self.error: str | None = None
        self.bad = False             # fetched or cached with the right hash, but does not load
        self.fetched = False
        self.message: list[bytes] | None = None   # the HEADER to hand the receiver again
        self.read_since = False      # messages were read while this ran: do not hand it back
        self.started = time.monotonic()
        self._player = player
        threading.Thread(target=self._run, daemon=True, name=f"facecast-model-{model_id[:8]}").start()

    def _progress(self):
        last = [0]

        def check(offset: int, total: int) -> None:
            if self.cancel.is_set():
                raise _Cancelled(f"model {self.model_id}: fetch cancelled")
            if offset < total and offset - last[0] < CHUNK_BYTES:   # spec/wire.md: only the last may be short
                raise ModelFetchError(f"{self.endpoint}: model reply: a chunk of {offset - last[0]} "
                                      f"bytes, not the {CHUNK_BYTES} asked, before the end of the file")
            last[0] = offset
        return check

    def _run(self) -> None:
        from facecast.model.modelio import load_model
        p = self._player
        try:
            path = p.cache.path(self.model_id)
            if self.endpoint is not None:
                p._log_limited("fetch", f"fetching model {self.model_id} from {self.endpoint} into {p.cache.folder}")
                path = fetch_model(p.ctx, self.endpoint, self.model_id, p.cache, p.curve,
                                   progress=self._progress())
                self.fetched = True
            try:
                model = load_model(path)
                if model.model_id != self.model_id:        # load_model checks the hash; this the name
                    raise _BadModelError(f"{path}: is model {model.model_id}, not {self.model_id}")
                p._warm(model)
            except Exception as exc:  # noqa: BLE001 - a file from the network: anything may fail
                self.bad = True
                self.error = f"model {self.model_id}: does not load ({type(exc).__name__}: {exc})"
                mark_bad = getattr(p.cache, "mark_bad", None)
                if mark_bad is not None:
                    mark_bad(self.model_id, self.error)     # the cache remembers it too, and deletes it
                try:
                    path.unlink(missing_ok=True)           # never parsed again, here or next run
                except OSError:
                    pass
                return
            self.model = model
        except Exception as exc:  # noqa: BLE001 - fetch errors (or a socket's): retried at the next HEADER
            self.error = str(exc) if isinstance(exc, FacecastError) else f"{type(exc).__name__}: {exc}"
            # unless the cache refused the file for what it holds (a cache that checks contents)
            self.bad = not isinstance(exc, _Cancelled) and p._cache_bad(self.model_id) is not None
        finally:
            self.done.set()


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
        self._models: OrderedDict[str, object] = OrderedDict()
        self.receiver = Receiver(self._model_for, loss, fits=self._fits)
        # Sound (spec/wire.md "Audio"): packets wait in ``audio`` for their time on the video's
        # display clock; ``_emitted`` keeps when the newest output frames were shown, to
        # measure A/V sync (``_present_audio``).
        from facecast.net.audio import AudioPlayout
        self.audio = AudioPlayout()
        self.receiver.on_audio = self._audio_in
        self._emitted: OrderedDict[int, float] = OrderedDict()
        self._sync_pending: deque = deque(maxlen=MAX_AUDIO_PENDING)
        self.av_sync_ms: deque[float] = deque(maxlen=MAX_SAMPLES)
        self.audio_unmatched = 0
        self._audio_first_rx: float | None = None
        self._video_lags: deque[float] = deque(maxlen=VIDEO_LAG_FRAMES)
        self._video_lag = 0.0
        self.timeline = Timeline(self.interp, 25.0, out_fps, jitter_frames, max_extrapolate)
        self._job: _ModelJob | None = None
        self._bad: OrderedDict[str, str] = OrderedDict()    # model id -> why it does not load
        self._start = 0.0
        self._last_log: dict[str, float] = {}
        self.bad_models = 0
        self.bad_model_headers = 0
        self.model_fetch_errors = 0
        self.clamped_canvas = 0
        self.absurd_poses = 0
        self.fetched_model: str | None = None
        self._retry: tuple[list[bytes], float] | None = None   # (HEADER, when to hand it back)
        self._first_rx: float | None = None      # when the first and the last message were read
        self._last_rx: float | None = None
        self._background = None
        self._shift = np.zeros(2)
        # Measurements over the newest MAX_SAMPLES (a long run, or a flood of frames, holds no more).
        self.latencies_ms: deque[float] = deque(maxlen=MAX_SAMPLES)
        self._recent_latencies: deque[float] = deque(maxlen=250)
        self.network_ms: deque[float] = deque(maxlen=MAX_SAMPLES)
        self.lateness_ms: deque[float] = deque(maxlen=MAX_SAMPLES)
        self.concealed = 0
        self.rendered = 0
        self.first_frame_s = None
        self.first_decoded_s = None
        self.first_message_s = None
        # When each session's first frame decoded (s from start), and the same as Unix time (to
        # compare across processes): the first MAX_SESSIONS sessions.
        self.session_first_s: list[float] = []
        self.session_first_wall: list[float] = []
        self._sessions_seen: set[int] = set()
        self.last_frame: np.ndarray | None = None
        self.samples: deque = deque(maxlen=MAX_SAMPLES)  # (index, stream_time, concealed) per output frame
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
            self._models.move_to_end(model_id)
            return self._models[model_id]
        if model_id in self._bad or self._cache_bad(model_id) is not None:
            self.bad_model_headers += 1
            raise _BadModelError(f"{self._bad.get(model_id) or self._cache_bad(model_id)}; refused")
        if self._job is not None:
            raise ModelPendingError(f"model {self._job.model_id}: being fetched or loaded")
        endpoint = None
        if not self.cache.has(model_id):
            endpoint = self.model_endpoint
            if endpoint is None:
                if "model_port" not in info:
                    # A version-2 HEADER may carry no info: no model service named yet is not
                    # "none" (model_port 0); a later HEADER, or the welcome, names it.
                    raise ModelFetchError(f"model {model_id}: not cached, and no HEADER of this "
                                          "session has named a model service yet")
                port = info.get("model_port", 0)
                if not port:
                    raise ForeignModelError(f"{self.endpoint}: the stream needs model {model_id}, "
                                            f"which is not in {self.cache.folder}, and the publisher "
                                            "offers no model service")
                endpoint = f"tcp://{endpoint_host(self.endpoint)}:{port}"
        self._job = _ModelJob(self, model_id, endpoint)
        raise ModelPendingError(f"model {model_id}: being {'fetched' if endpoint else 'loaded'}")

    def _finish_job(self) -> None:
        """The model job is done: keep its model (and hand its HEADER back) or remember why not."""
        job, self._job = self._job, None
        if job.model is not None:
            self._models[job.model_id] = job.model
            while len(self._models) > MAX_MODELS_HELD:
                self._models.popitem(last=False)
            if job.fetched:
                self.fetched_model = job.model_id
            if job.message is not None and not job.read_since:
                self.feed(job.message, self._clock(), self._start, replay=True)
            return
        self.receiver.last_error = job.error
        if not job.bad:
            self.model_fetch_errors += 1        # retried at the next HEADER naming it, or this one
            if job.message is not None:
                self._retry = (job.message, time.monotonic() + MODEL_RETRY_S)
        if job.bad:
            self.bad_models += 1
            self._bad[job.model_id] = job.error
            while len(self._bad) > MAX_BAD_MODELS:
                self._bad.popitem(last=False)
        self._log_limited("error", f"{job.error}{'; deleted from the cache' if job.bad else ''}")

    def _log_limited(self, kind: str, text: str) -> None:
        """Log, a line of each kind at most every LOG_INTERVAL_S: a flood of bad model ids is
        not a flood of lines (each is counted)."""
        now = time.monotonic()
        if now - self._last_log.get(kind, -LOG_INTERVAL_S) >= LOG_INTERVAL_S:
            self._last_log[kind] = now
            self.log(text)

    def _cache_bad(self, model_id: str) -> str | None:
        """Why the model cache refuses ``model_id``, if it keeps such a list (net/models.py)."""
        bad = getattr(self.cache, "bad", None)
        return bad(model_id) if bad is not None else None

    def _fits(self, header, model) -> str | None:
        rate = float(header.rate)
        if not MIN_RATE <= rate <= MAX_RATE:
            return f"rate: {rate:g} fps, this player shows {MIN_RATE:g}..{MAX_RATE:g}"
        return None

    def _warm(self, model) -> None:
        """Build the renderer's matrices now, before the display clock starts, not at frame 1."""
        if self.render_frames:
            self.renderer.prepare(model)

    # ------------------------------------------------------------ rendering

    def _canvas(self, model, frame: FrameParams) -> bool:
        """Make the canvas (False: this frame cannot size it; the next one will be tried)."""
        plate = plate_of(model)
        if plate is not None and plate.image.shape[0] * plate.image.shape[1] <= MAX_CANVAS_PIXELS:
            # A model with a background plate: the canvas is the plate, in the stream's own
            # image coordinates (no crop, no shift; --size does not apply). Its reader allows
            # 2048 x 2048; one of more than MAX_CANVAS_PIXELS gets the canvas below instead.
            self._background, self._shift = plate.image, np.zeros(2)
            return True
        if self.size is not None:
            w, h = self.size
            self._background = np.full((h, w, 3), 128, np.uint8)
            return True
        # A crop around the first face, half its size again on every side, even-sized,
        # clamped around its centre to MAX_CANVAS_SIDE a side and MAX_CANVAS_PIXELS.
        lm = model.renderer.landmarks(frame.pose, padded_c(model, frame.c))
        if not np.isfinite(lm).all():
            return False
        lo, hi = lm.min(axis=0), lm.max(axis=0)
        pad = 0.5 * (hi - lo)
        lo, hi = np.floor(lo - pad), np.ceil(hi + pad)
        size = hi - lo
        if (size < 16).any() or (size > MAX_CANVAS_SIDE).any() or size[0] * size[1] > MAX_CANVAS_PIXELS:
            # An absurd first face (a pose scaled 400x, or 0x): the canvas is clamped around
            # its centre; later faces are drawn into it, clipped (the renderer never draws
            # outside the canvas).
            self.clamped_canvas += 1
            centre = (lo + hi) / 2
            size = np.clip(size, 16, MAX_CANVAS_SIDE)
            if size[0] * size[1] > MAX_CANVAS_PIXELS:
                size = np.maximum(16.0, size * math.sqrt(MAX_CANVAS_PIXELS / (size[0] * size[1])))
            size = 2 * np.floor(size / 2)
            lo = np.floor(centre - size / 2)
        w, h = (int(v) + int(v) % 2 for v in size)
        self._background = np.full((h, w, 3), 128, np.uint8)
        self._shift = -lo
        return True

    def _absurd(self, model, pose: np.ndarray, c: np.ndarray) -> bool:
        """A face that is not finite, or lies further than MAX_COORD pixels from the canvas."""
        if not (np.isfinite(pose).all() and np.isfinite(c).all()):
            return True
        lm = model.renderer.landmarks(pose, padded_c(model, c))
        h, w = self._background.shape[:2]
        return not (np.isfinite(lm).all() and lm.min() > -MAX_COORD
                    and lm.max() < MAX_COORD + max(w, h))

    def _render(self, frame: FrameParams) -> np.ndarray | None:
        model = self.receiver.model
        if model is None:
            return self.last_frame
        if getattr(self, "_plate", None) is not plate_of(model):
            self._plate, self._background = plate_of(model), None    # another plate: a new canvas
        if self._background is None and not self._canvas(model, frame):
            self.absurd_poses += 1
            return self.last_frame
        pose = np.array(frame.pose, dtype=np.float64)
        pose[2:] += self._shift            # into the canvas cropped around the first face
        if self._absurd(model, pose, np.asarray(frame.c, dtype=np.float64)):
            self.absurd_poses += 1
            return self.last_frame
        moved = FrameParams(frame.pts, pose, frame.c, frame.segments)
        return self.renderer.render(model, moved, self._background)

    # ------------------------------------------------------------ state

    def state(self) -> dict:
        r = self.receiver
        header = r.header
        return {
            "model": header.model_id if header else None,
            "state": ("playing" if self.rendered and not r.ended else
                      "ended" if r.ended else "waiting for the stream"),
            "frames": self.rendered,
            "fps": self.timeline.out_fps,
            "kbps": r.info.get("kbps"),
            **self._rates(),
            "lost_packets": r.stats["lost_packets"],
            "concealed_frames": self.concealed,
            "malformed": r.stats["malformed"],
            "latency_ms_p50": percentile(self._recent_latencies, 50),
            "latency_ms_p99": percentile(self._recent_latencies, 99),
            "interp": self.interp.name,
            # the stream's sound as its info announces it (None: none); an mp4 sink adds
            # an audio stream when its first frame's state names one
            "audio": r.info.get("audio_codec"),
        }

    def _rates(self) -> dict:
        """received_kbps (the bitstream packets) and wire_kbps (every byte of every frame),
        both per second between the first and the last message received (the time
        the socket was read, whatever the display did meanwhile): their ratio is the
        wire's overhead."""
        r = self.receiver
        seconds = (self._last_rx - self._first_rx) if self._first_rx is not None else 0.0
        if seconds <= 0:
            return {"received_kbps": None, "wire_kbps": None}
        return {"received_kbps": round(8 * r.stats["packet_bytes"] / seconds / 1000, 3),
                "wire_kbps": round(8 * r.stats["wire_bytes"] / seconds / 1000, 3)}

    def summary(self) -> dict:
        r = self.receiver
        out = {
            "frames": self.rendered,
            **self._rates(),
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
            # The publisher's aggregation (its info's max_delay_ms), which the buffer grew by.
            "max_delay_ms": r.info.get("max_delay_ms", 0),
            "session_first_s": list(self.session_first_s),
            "session_first_wall": list(self.session_first_wall),
            "first_message_s": self.first_message_s,
            "reanchored": self.timeline.reanchored,
            "reanchored_gaps": self.timeline.reanchored_gaps,
            "reanchored_late": self.timeline.reanchored_late,
            "skipped_frames": self.skipped,
            "resubscribed": self.resubscribed,
            "clamped_canvas": self.clamped_canvas,
            "absurd_poses": self.absurd_poses,
            "bad_models": self.bad_models,
            "bad_model_headers": self.bad_model_headers,
            "model_fetch_errors": self.model_fetch_errors,
        }
        out.update({k: v for k, v in r.stats.items() if k not in out})
        audio = self._audio_summary()
        if audio:
            out["display_lateness_ms_p99"] = out["sync_error_ms_p99"]
            out["display_lateness_ms_max"] = out["sync_error_ms_max"]
            out.update(audio)
            out["sync_error_ms_max"] = audio["av_sync_ms_max"]
        return out

    # ------------------------------------------------------------ sound

    def _audio_in(self, got) -> None:
        """An AUDIO packet from the receiver: queued until its time."""
        if self._audio_first_rx is None:
            self._audio_first_rx = time.monotonic()
        self.audio.add(got.session, got.pts, got.data, got.samples)

    def _audio_due(self, session: int, pts: int) -> float | None:
        """When the sound at audio ``pts`` is due on the display clock: where the timeline
        puts that source instant (``pts / 48000`` s = stream time ``pts / 48000 * rate``)."""
        tl = self.timeline
        if tl.anchor is None or tl.session != session:
            return None
        from facecast.net.audio import SAMPLE_RATE
        arrival, p0, _ = tl.anchor
        lag = min(max(0.0, self._video_lag), MAX_VIDEO_LAG_S * self.speed)
        return arrival + tl.delay + pts / SAMPLE_RATE - p0 / tl.rate + lag

    def _next_audio_due(self) -> float | None:
        """When the next audio packet is to be handed over (its due time less the lead)."""
        head = self.audio.head()
        due = None if head is None else self._audio_due(head[0], head[1])
        return None if due is None else due - AUDIO_LEAD_S * self.speed

    def _present_audio(self, now: float) -> None:
        """Play every audio packet now due (``now``, the display clock) into the sinks that
        take sound, and note its presentation time for the A/V sync."""
        from facecast.net.audio import SAMPLE_RATE, AudioChunk
        tl = self.timeline
        while (head := self.audio.head()) is not None:
            session, pts = head[0], head[1]
            if tl.session is not None and session != tl.session and tl.anchor is not None:
                self.audio.drop()                     # a session the display has left
                continue
            due = self._audio_due(session, pts)
            # Handed to the outputs up to AUDIO_LEAD_S ahead, as a sound device is fed: it is
            # heard at its due time, or when handed over if that is later.
            if due is None or due > now + AUDIO_LEAD_S * self.speed:
                return
            if (now - due) / self.speed > AUDIO_MAX_LATE_S:
                self.audio.drop()
                continue
            heard = max(due, now)
            session, start_pts, pcm = self.audio.present()
            rate = tl.rate
            chunk = AudioChunk(pcm, start_pts / SAMPLE_RATE * rate, rate,
                               due=(heard + (start_pts - pts) / SAMPLE_RATE) / self.speed)
            for sink in self.sinks:
                write = getattr(sink, "write_audio", None)
                if write is not None:
                    write(chunk)
            # The output frame showing this instant, and where between it and the next.
            _, p0, k0 = tl.anchor
            position = k0 + (pts / SAMPLE_RATE * rate - p0) * tl.out_fps / rate
            k = math.floor(position + 1e-9)
            self._sync_pending.append((k, position - k, heard))
        self._resolve_sync()

    def _resolve_sync(self) -> None:
        """A/V sync of the audio packets presented whose two video frames are shown:
        |its presentation time - the video's presentation time of the same source instant|
        (between the two output frames around it, in proportion)."""
        while self._sync_pending:
            k, frac, at = self._sync_pending[0]
            if self.timeline.next_index <= k + 1:
                return                               # frame k + 1 not yet shown
            self._sync_pending.popleft()
            if k not in self._emitted or k + 1 not in self._emitted:
                self.audio_unmatched += 1            # skipped frames: no presentation to compare
                continue
            video = self._emitted[k] + frac * (self._emitted[k + 1] - self._emitted[k])
            self.av_sync_ms.append(abs(at - video) / self.speed * 1000)

    def _audio_summary(self) -> dict:
        """The sound's counts, when the stream has any (``audio_kbps``: its AUDIO messages'
        packet bytes per second over the time messages were read)."""
        a, r = self.audio.stats, self.receiver.audio_stats
        if not r["audio_messages"] and "audio_codec" not in self.receiver.info:
            return {}
        seconds = (self._last_rx - self._first_rx) if self._first_rx is not None else 0.0
        return {"audio": self.receiver.info.get("audio_codec"),
                "audio_packets": r["audio_packets"], "audio_lost": r["audio_lost"],
                "audio_kbps": round(8 * r["audio_bytes"] / seconds / 1000, 3) if seconds > 0 else None,
                **a, "audio_unmatched": self.audio_unmatched,
                "av_sync_ms_p50": percentile(self.av_sync_ms, 50),
                "av_sync_ms_p99": percentile(self.av_sync_ms, 99),
                "av_sync_ms_max": round(max(self.av_sync_ms), 3) if self.av_sync_ms else None,
                # With sound, the sync error is the A/V one (without, the display's lateness).
                "sync_error_ms_p99": percentile(self.av_sync_ms, 99),
                **{k: v for k, v in r.items() if k not in ("audio_packets", "audio_lost")}}

    # ------------------------------------------------------------ the loop

    def feed(self, frames: list[bytes], arrival: float, start: float, replay: bool = False) -> None:
        """One message into the receiver and the timeline (arrival on the player's clock);
        ``replay``: a HEADER handed back, not counted again in the wire's bytes."""
        header_before, job_before = self.receiver.header, self._job
        if self.first_message_s is None:
            self.first_message_s = round((arrival - start) / self.speed, 4)
        if not replay:
            self._last_rx = time.monotonic()
            if self._first_rx is None:
                self._first_rx = self._last_rx
        received = self.receiver.handle(frames, arrival, replay=replay)
        if self._job is not None and self._job is not job_before:
            self._job.message = list(frames)       # this HEADER started a model job: kept for later
        for got in received:
            if self.first_decoded_s is None:
                self.first_decoded_s = (arrival - start) / self.speed
            if got.session not in self._sessions_seen and len(self._sessions_seen) < MAX_SESSIONS:
                self._sessions_seen.add(got.session)
                self.session_first_s.append(round((arrival - start) / self.speed, 4))
                self.session_first_wall.append(round(time.time(), 4))
            # Latency from the frame's own time (an aggregated packet waited at the publisher).
            self.timeline.add(got.session, got.frame, got.send_us if got.ready_us is None else got.ready_us,
                              arrival)
            self.network_ms.append(time.time_ns() / 1e6 - got.send_us / 1e3)
        if self.receiver.header is not header_before and self.receiver.header is not None:
            rate = float(self.receiver.header.rate)
            self.timeline.set_rate(rate, self.out_fps, self._jitter_for(rate))

    def _still_wanted(self, message: list[bytes]) -> bool:
        """Whether a HEADER kept for a retry is still of the current session and not yet taken."""
        try:
            msg = wire.parse_message(message)
        except wire.WireError:
            return False
        r = self.receiver
        return msg.envelope.session == r.session and msg.stream_header != r.header_bytes

    def _jitter_for(self, rate: float) -> int:
        """The jitter buffer in frames: ``--jitter`` plus the publisher's aggregation delay
        (its info's max_delay_ms, bounded by the parser), so a packet held back that long
        still arrives before it is due."""
        held_ms = self.receiver.info.get("max_delay_ms", 0)
        return self.jitter_frames + math.ceil(held_ms * rate / 1000.0 - 1e-9)

    def emit(self, start: float, now: float) -> None:
        """Render one output frame (the next one) into the sinks."""
        sample = self.timeline.pop()
        frame = self._render(sample.frame) if self.render_frames else None
        wall_us = time.time_ns() / 1e3
        if sample.concealed:
            self.concealed += 1
        elif sample.newest_send_us is not None:
            self.latencies_ms.append((wall_us - sample.newest_send_us) / 1e3)
            self._recent_latencies.append(self.latencies_ms[-1])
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
        # Its presentation time, for the A/V sync: when the outputs had it (rendered, written).
        shown_at = self._clock()
        self._emitted[sample.index] = shown_at
        while len(self._emitted) > MAX_EMITTED:
            self._emitted.popitem(last=False)
        if not math.isnan(sample.due):
            # The pictures come this long after their time (rendering): the sound waits as
            # long (the median over the last VIDEO_LAG_FRAMES), as a lip-sync delay does.
            self._video_lags.append(shown_at - sample.due)
            self._video_lag = float(np.median(self._video_lags))

    def _subscribe(self) -> zmq.Socket:
        sub = configure(self.ctx.socket(zmq.SUB), self.curve, server=False, max_frame=MAX_BROADCAST_FRAME)
        sub.setsockopt(zmq.RCVHWM, RCVHWM)
        for topic in wire.TOPICS:                  # every wire version, before connecting (the
            sub.setsockopt(zmq.SUBSCRIBE, topic)   # publisher's welcome HEADER comes first)
        connect(sub, self.endpoint)
        return sub

    def _clock(self) -> float:
        return time.monotonic() * self.speed

    def _due(self, last_due: float | None) -> float | None:
        due = self.timeline.due_time()
        if due is None and self.timeline.last_vector is not None and last_due is not None:
            due = last_due + 1.0 / self.timeline.out_fps       # holding between sessions
        return due

    def _read(self, sub, wait: float, last_message: float, start: float):
        """Wait up to ``wait`` s for messages and feed them (or for a model on its way);
        reopen the socket after ``resubscribe_s`` of silence. (sub, last_message)."""
        job = self._job
        if job is not None and time.monotonic() - job.started < MODEL_WAIT_S:
            # A model on its way: leave the socket unread (the packets after its
            # HEADER wait there), but keep the clock, the display and stop.
            if job.done.wait(wait):
                self._finish_job()
            last_message = time.monotonic()
        elif sub.poll(int(wait * 1000)):
            last_message = time.monotonic()
            for _ in range(RCVHWM):                # then emit, and check stop
                try:
                    msg = sub.recv_multipart(zmq.NOBLOCK, copy=True)
                except zmq.Again:
                    break
                job = self._job
                if job is not None:
                    job.read_since = True
                self.feed(msg, self._clock(), start)
                if job is None and self._job is not None:
                    break                          # a model job began: read no further
        elif time.monotonic() - last_message > self.resubscribe_s:
            sub.close(0)
            sub = self._subscribe()
            self.resubscribed += 1
            last_message = time.monotonic()
        if self._job is not None and self._job.done.is_set():
            self._finish_job()
        if self._retry is not None and self._job is None and time.monotonic() >= self._retry[1]:
            message, self._retry = self._retry[0], None
            if self._still_wanted(message):
                self.feed(message, self._clock(), start, replay=True)
        return sub, last_message

    def _emit_due(self, start: float, last_due, stopped, frames: int | None):
        """Emit every output frame now due (passing over those too late to show);
        (last due time, whether ``frames`` frames have been shown)."""
        now = self._clock()
        due = self._due(last_due)
        while due is not None and due <= now and not stopped():
            now = self._clock()
            late = now - due
            if self.skip_late is not None and self.rendered and \
                    late > self.skip_late / self.timeline.out_fps:
                # Every frame due more than skip_late periods ago, passed over at once.
                n = max(1, math.ceil(late * self.timeline.out_fps - self.skip_late))
                self.timeline.skip(n)
                self.skipped += n
                due += (n - 1) / self.timeline.out_fps
            else:
                self.emit(start, now)
            last_due = due
            if frames is not None and self.rendered >= frames:
                return last_due, True
            due = self.timeline.due_time()
            if due is None:
                due = last_due + 1.0 / self.timeline.out_fps
        return last_due, False

    def _played_out(self) -> bool:
        """The END of the session on display has come and its last frame has been shown
        (an END of another session ends nothing here)."""
        tl = self.timeline
        return (self.receiver.ended and self.receiver.session == tl.session and tl.anchor is not None
                and tl.last_pts is not None and tl.stream_time(tl.next_index) > tl.last_pts)

    def run(self, frames: int | None = None, timeout_s: float | None = None, stop=None) -> dict:
        """Play until ``frames`` frames, the stream's END (played out), ``timeout_s`` or ``stop``.

        Every wait is at most 50 ms and every frame emitted checks ``stop`` and the
        timeout, so a set ``stop`` ends this within about 50 ms, whatever arrives.
        """
        if self.model_path is not None and self._held is None:
            # The model the receiver holds is ready before it subscribes: joining costs
            # only the wait for the next HEADER and intra packet.
            from facecast.model.modelio import load_model
            self._held = load_model(self.model_path)
            self._warm(self._held)
        sub = self._subscribe()
        last_message = time.monotonic()
        start = self._start = self._clock()
        real_start = time.monotonic()
        last_due = None

        def stopped() -> bool:
            return (stop is not None and stop.is_set()) or \
                (timeout_s is not None and time.monotonic() - real_start > timeout_s)

        try:
            while not stopped():
                due = self._due(last_due)
                audio_due = self._next_audio_due()        # the sound's time, too
                if audio_due is not None:
                    due = audio_due if due is None else min(due, audio_due)
                wait = 0.05 if due is None else min(0.05, max(0.0, (due - self._clock()) / self.speed))
                sub, last_message = self._read(sub, wait, last_message, start)
                last_due, enough = self._emit_due(start, last_due, stopped, frames)
                self._present_audio(self._clock())
                if enough:
                    return self.summary()
                if self._played_out():
                    break
            return self.summary()
        finally:
            sub.close(0)
            if self._job is not None:
                self._job.cancel.set()          # a daemon thread: it ends at its next chunk
