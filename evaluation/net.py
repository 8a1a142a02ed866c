"""The broadcast on loopback, measured: ``facecast eval net`` and the broadcast benchmarks' processes.

Two parts, each usable alone.

**The commands as processes** (``facecast_command``, ``start_command``, ``stop_command``,
``rss_mb``): ``facecast serve``, ``relay`` and ``play`` run as the real commands in their
own processes on 127.0.0.1, so a measure is the product's, not that of threads sharing
one interpreter lock. Their stderr and stdout go to files, never to pipes left unread
(a pipe fills at 64 KiB, and then the command blocks in the middle of a soak).

**eval net** (``eval_net``). For each clip (held out by default: not in the model's meta
``clips``):

1. its parameters are projected from the corpus landmarks and encoded two-pass at
   ``kbps`` (as ``facecast encode``), one stream file per clip;
2. ``facecast serve MODEL STREAM --full-model`` sends it once, in real time, on
   127.0.0.1 (a process of its own), after ``warmup_s`` of serving models only;
3. this process plays it with the player of ``facecast play`` (``Player``, the same
   object and options: the interpolation plugin, the jitter buffer, ``--simulate-loss``
   as ``LossModel(loss, burst, seed)``), rendering every frame as ``play`` does (unless
   ``render=False``: on a loaded machine the drawing alone can make the display fall
   behind and pass frames over, which then dominates the figures), and keeps the
   parameters of every frame it showed, with its stream time;
4. each frame of the clip is scored against the corpus's original frame as ``facecast
   eval codec`` scores a decoded one: the parameters shown at its time are rendered
   onto the original and the face-region error pooled (``ErrorPool``); a frame the
   player never showed (passed over because the display fell behind) counts as the
   frame shown before it, which is what stayed on the screen. ``psnr_lossless_db`` is
   the same stream decoded whole, without the network (every frame at its time): the
   stream's own quality, so ``psnr_lossless_db - psnr_db`` is what loss and lateness cost.

Definitions of the other figures (pooled over clips): ``kbps`` the stream files' bytes
per second of stream; ``wire_kbps`` the bytes of every ZeroMQ frame the player received,
envelopes included, per second between its first and last message (``play --json``'s);
``latency_ms_*`` from each frame's time at the publisher to its display, over every
frame shown that was not concealed; ``late_frames`` frames shown concealed although
their packet did arrive, after the frame's display time (late, not lost);
``skipped_frames`` frames passed over by the display; ``sync_error_ms_p99`` the
audio/video sync error the player reports for a stream with audio (None for a
stream without: then it is not measured), the largest of the clips'.
``loss.applied`` is the share of PACKET messages the simulated loss dropped.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from facecast.errors import FacecastError

__all__ = ["LOOPBACK", "Started", "eval_net", "facecast_command", "free_port", "one_thread_env",
           "read_json_lines", "rss_mb", "spawn_command", "start_command", "stop_command"]

LOOPBACK = "tcp://127.0.0.1:*"          # bind on loopback, any free port
START_TIMEOUT_S = 120.0                 # a command must print its JSON start line by then
STOP_TIMEOUT_S = 10.0                   # a stopped command has this long before it is killed
MAX_TAIL_CHARS = 2000                   # of a failed command's stderr, in an error message


# ---------------------------------------------------------------- the commands as processes


def facecast_command(*args) -> list[str]:
    """The argv of ``facecast ARGS`` run with this interpreter."""
    return [sys.executable, "-m", "facecast", *map(str, args)]


def one_thread_env() -> dict:
    """This environment with one BLAS thread: several commands share the machine's cores."""
    return dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Started:
    """A command started in its own process: its JSON start line and where its output goes."""

    proc: subprocess.Popen
    info: dict                  # the JSON line serve and relay print on stderr once bound
    stderr: Path
    stdout: Path
    name: str

    def tail(self) -> str:
        """The end of its stderr (for an error message)."""
        try:
            return self.stderr.read_text(errors="replace")[-MAX_TAIL_CHARS:]
        except OSError:
            return ""


def start_command(argv: list[str], name: str, folder: Path, env: dict | None = None,
                  timeout_s: float = START_TIMEOUT_S) -> Started:
    """Start ``argv`` with stderr and stdout in ``folder/NAME.err|.out``; wait for the first
    stderr line that is a JSON object (``serve`` and ``relay`` print one when bound).

    A command that exits first, or prints none within ``timeout_s``, is a ``FacecastError``
    quoting its stderr."""
    started = spawn_command(argv, name, folder, env)
    proc, err = started.proc, started.stderr
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        lines = read_json_lines(err)
        if lines:
            started.info = lines[0]
            return started
        if proc.poll() is not None:
            raise FacecastError(f"{name} exited ({proc.returncode}) before it started: {started.tail()}")
        time.sleep(0.05)
    stop_command(proc)
    raise FacecastError(f"{name} did not start within {timeout_s:g} s: {started.tail()}")


def spawn_command(argv: list[str], name: str, folder: Path, env: dict | None = None) -> Started:
    """Start ``argv`` with stderr and stdout in ``folder/NAME.err|.out``, without waiting."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    err, out = folder / f"{name}.err", folder / f"{name}.out"
    with open(err, "wb") as e, open(out, "wb") as o:
        proc = subprocess.Popen(argv, stdout=o, stderr=e, stdin=subprocess.DEVNULL,
                                env=env or one_thread_env())
    return Started(proc, {}, err, out, name)


def read_json_lines(path: Path) -> list[dict]:
    """Every line of ``path`` that is a JSON object, in order (the rest is the commands' log)."""
    try:
        text = Path(path).read_text(errors="replace")
    except OSError:
        return []
    found = []
    for line in text.splitlines():
        line = line.strip()
        if line.startswith("{"):
            try:
                value = json.loads(line)
            except json.JSONDecodeError:
                continue                # a line being written
            if isinstance(value, dict):
                found.append(value)
    return found


def stop_command(proc: subprocess.Popen, timeout_s: float = STOP_TIMEOUT_S) -> int:
    """SIGTERM (a clean stop: the commands print their summaries), then SIGKILL after
    ``timeout_s``; its exit status (negative: the signal that ended it)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def rss_mb(pid: int) -> float | None:
    """Resident memory of process ``pid`` in MiB (VmRSS of /proc/PID/status), None if gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0        # kB
    except (OSError, ValueError, IndexError):
        return None
    return None


# ---------------------------------------------------------------- eval net


@dataclass(frozen=True)
class NetSettings:
    """How each clip is encoded, sent and played (``facecast eval net``'s options)."""

    kbps: float
    loss: float = 0.0
    burst: int = 1
    seed: int = 0
    intra_s: float = 0.5
    frames_per_packet: int = 1
    wire_delay_ms: int = 120            # serve --wire-delay
    jitter: int = 3                     # play --jitter
    interp: str = "linear"              # play --interp
    warmup_s: float = 2.0               # serve --warmup: the player subscribes meanwhile
    render: bool = True                 # the player draws each frame, as play does (False: it
                                        # times and conceals them only; the scoring renders)
    audio: bool = True                  # send the clip's sound beside it (serve --audio-from)


@dataclass
class _Pool:
    """Squared error and value counts by region, as ``ErrorPool`` keeps them, summed from
    one ``ErrorPool`` per frame (each frame's kept, so one render serves two scorings)."""

    sse: dict = field(default_factory=lambda: {"face": 0.0, "mouth": 0.0, "eyes": 0.0})
    count: dict = field(default_factory=lambda: {"face": 0, "mouth": 0, "eyes": 0})

    def add(self, one) -> None:
        for region in self.sse:
            self.sse[region] += one.sse[region]
            self.count[region] += one.count[region]

    def psnr(self, region: str = "face") -> float | None:
        from facecast.model.regions import psnr_from_mse

        if not self.count[region]:
            return None
        value = psnr_from_mse(self.sse[region] / self.count[region])
        return round(float(value), 3) if math.isfinite(value) else None


@dataclass
class _Played:
    """What the player showed of one clip, and its counts."""

    summary: dict
    shown: dict                  # stream pts -> FrameParams shown at that time
    latencies_ms: list
    late_frames: int
    messages: int                # PACKET messages the simulated loss saw
    dropped: int                 # and dropped
    serve_status: int
    wire_seconds: float | None   # first to last message received


def eval_net(model_path, corpus_path, kbps: float, loss: float = 0.0, burst: int = 1,
             clips: int | None = None, seed: int = 0, held_out: bool = True,
             settings: NetSettings | None = None, progress: bool = False, log=None) -> dict:
    """Serve and play every clip on loopback and measure (see the module docstring).

    ``settings`` overrides the encoding and playing options (``kbps``, ``loss``, ``burst``
    and ``seed`` given here win). ``log``: one line of progress (default stderr)."""
    from dataclasses import replace

    from facecast.corpus.reader import Corpus, held_out_corpus, open_corpus
    from facecast.errors import CorpusError
    from facecast.model.modelio import load_model
    from facecast.progress import track

    settings = replace(settings or NetSettings(kbps), kbps=kbps, loss=loss, burst=burst, seed=seed)
    log = log or (lambda text: print(f"facecast: eval net: {text}", file=sys.stderr, flush=True))
    model = load_model(model_path)
    corpus = open_corpus(corpus_path)
    corpus = held_out_corpus(model, corpus, clips) if held_out else Corpus(corpus.root, corpus.clips[:clips])
    started = time.perf_counter()
    played_pool, exact_pool = _Pool(), _Pool()
    rows, latencies, totals = [], [], _Totals()
    with tempfile.TemporaryDirectory(prefix="facecast-eval-net-") as scratch:
        for clip in track(list(corpus.clips), f"eval net at {kbps:g} kbit/s", enabled=progress):
            row = _one_clip(model, model_path, Corpus(corpus.root, (clip,)), settings,
                            Path(scratch) / clip.name, played_pool, exact_pool, latencies, totals)
            if row is None:
                log(f"{clip.name}: no frame with landmarks; skipped")
                continue
            rows.append(row)
            if not progress:
                log(f"{clip.name}: {row['psnr_db']} dB played, {row['psnr_lossless_db']} dB lossless, "
                    f"{row['lost_packets']} packets lost")
    if not rows:
        raise CorpusError(f"{corpus.root}: no clip with landmarks to send")
    return _figures(model, model_path, corpus.root, settings, held_out, rows, played_pool,
                    exact_pool, latencies, totals, time.perf_counter() - started)


@dataclass
class _Totals:
    """Sums over clips of what is pooled by adding."""

    stream_bytes: int = 0
    periods: int = 0
    rate: float = 25.0
    wire_bytes: int = 0
    wire_seconds: float = 0.0
    messages: int = 0
    dropped: int = 0
    sync_p99: list = field(default_factory=list)
    counts: dict = field(default_factory=dict)

    def count(self, key: str, value) -> None:
        self.counts[key] = self.counts.get(key, 0) + int(value or 0)


def _one_clip(model, model_path, one, settings: NetSettings, folder: Path, played_pool: _Pool,
              exact_pool: _Pool, latencies: list, totals: _Totals) -> dict | None:
    """Encode, serve, play and score one clip; its row (None: no frame with landmarks)."""
    from facecast.codec.bitstream import write_stream
    from facecast.model.clips import clip_params

    item = next(iter(clip_params(model, one, keep_images=True)), None)
    if item is None:
        return None
    header, packets = _encode(model, item, settings)
    folder.mkdir(parents=True, exist_ok=True)
    stream = folder / "stream.fcs"
    size = write_stream(stream, header, packets)
    rate = float(header.rate)
    periods = item.sequence.n_periods
    exact = _reference_frames(model, header, packets)
    clip_seed = zlib.crc32(f"{one.clips[0].name}:{settings.seed}".encode())
    sound = item.clip.video if settings.audio else None
    played = _serve_and_play(model_path, stream, settings, clip_seed, periods / rate, folder, sound)
    clip_exact, clip_played, cache = _Pool(), _Pool(), {}
    exact_scored = _score(model, item, exact, clip_exact, cache)
    played_scored = _score(model, item, played.shown, clip_played, cache)
    exact_pool.add(clip_exact)
    played_pool.add(clip_played)
    latencies += played.latencies_ms
    s = played.summary
    totals.stream_bytes += size
    totals.periods += periods
    totals.rate = rate
    totals.wire_bytes += s.get("wire_bytes", 0) or 0
    totals.wire_seconds += played.wire_seconds or 0.0
    totals.messages += played.messages
    totals.dropped += played.dropped
    sync = _sync_error(s)
    if sync is not None:
        totals.sync_p99.append(sync)
    for key in ("lost_packets", "concealed_frames", "skipped_frames", "undecodable_packets",
                "guessed_reference_packets"):
        totals.count(key, s.get(key))
    totals.count("late_frames", played.late_frames)
    totals.count("frames", len(item.sequence.pts))
    totals.count("frames_played", s.get("frames"))
    totals.count("frames_not_shown", played_scored["missing"])
    return {
        "clip": one.clips[0].name,
        "frames": len(item.sequence.pts),
        "frames_played": s.get("frames"),
        "kbps": round(8 * size * rate / periods / 1000, 3),
        "wire_kbps": s.get("wire_kbps"),
        "psnr_db": clip_played.psnr(),
        "psnr_lossless_db": clip_exact.psnr(),
        "latency_ms_p50": _percentile(played.latencies_ms, 50),
        "latency_ms_p99": _percentile(played.latencies_ms, 99),
        "sync_error_ms_p99": sync,
        "late_frames": played.late_frames,
        "skipped_frames": s.get("skipped_frames"),
        "concealed_frames": s.get("concealed_frames"),
        "lost_packets": s.get("lost_packets"),
        "loss_applied": round(played.dropped / played.messages, 4) if played.messages else None,
        "frames_not_shown": played_scored["missing"],
        "frames_held": played_scored["held"],
        "lossless_frames_held": exact_scored["held"],
        "serve_status": played.serve_status,
    }


def _encode(model, item, settings: NetSettings):
    """(header, packets) of one clip encoded two-pass at the rate, as ``facecast encode`` does
    (a multi-segment model's weights coded against the c the decoder holds)."""
    from facecast.codec.encoder import encode_all
    from facecast.codec.ratecontrol import plan_two_pass
    from facecast.model.segments import sequence_with_segments

    seq = item.sequence
    if model.segments:
        seq = sequence_with_segments(model, seq, item.images, item.landmarks)
    settings_, schedule = plan_two_pass(model, settings.kbps, seq, seq.rate,
                                        intra_seconds=settings.intra_s,
                                        frames_per_packet=settings.frames_per_packet)
    encoder, packets = encode_all(settings_, seq.frames(), schedule)
    if model.segments:
        decoded = {p: (r[:4], r[4:4 + settings_.header.n_c]) for p, r in encoder.reconstructions.items()}
        seq = sequence_with_segments(model, seq, item.images, item.landmarks, decoded)
        encoder, packets = encode_all(settings_, seq.frames(), schedule)
    return settings_.header, packets


def _reference_frames(model, header, packets) -> dict:
    """pts -> FrameParams of the stream decoded whole (what a lossless receiver shows)."""
    from facecast.codec.bitstream import Decoder
    from facecast.params import FrameParams

    decoder = Decoder(header, model)
    out = {}
    for p in packets:
        for f in decoder.decode(bytes(p)):
            out[int(f.pts)] = FrameParams(int(f.pts), np.asarray(f.pose), np.asarray(f.c),
                                          tuple(f.segments))
    return out


def _score(model, item, shown: dict, pool: _Pool, cache: dict) -> dict:
    """Add the face error of every frame of the clip as shown (``shown``: pts -> FrameParams)
    to ``pool``; a frame not shown counts as the last one shown before it (held on screen),
    and one before any frame is not counted (``missing``). ``cache`` holds each pts's
    (vector, error) so the same parameters are rendered once."""
    from facecast.model.regions import ErrorPool

    last, held, missing = None, 0, 0
    for pts, image, landmarks in zip(item.sequence.pts, item.images, item.landmarks):
        frame = shown.get(int(pts))
        if frame is None:
            if last is None:
                missing += 1
                continue
            held += 1
            frame = last
        last = frame
        vector = frame.vector
        hit = cache.get(int(pts))
        if hit is not None and len(hit[0]) == len(vector) and np.array_equal(hit[0], vector) \
                and hit[2] == _segments_key(frame):
            pool.add(hit[1])
            continue
        one = ErrorPool()
        one.add(image, _rebuilt(model, frame, image), landmarks)
        cache[int(pts)] = (vector, one, _segments_key(frame))
        pool.add(one)
    return {"held": held, "missing": missing}


def _segments_key(frame) -> tuple:
    return tuple(None if s is None else np.asarray(s).tobytes() for s in frame.segments)


def _rebuilt(model, frame, image):
    """The decoder's picture of ``frame`` composited onto the original ``image``."""
    from facecast.model.combined import render
    from facecast.model.segments import render_with_segments

    if not model.segments:
        return render(model, frame.pose, frame.c, image)
    segments = list(frame.segments) + [None] * (len(model.segments) - len(frame.segments))
    return render_with_segments(model, frame.pose, frame.c, segments, image)


class _CountingLoss:
    """``LossModel``'s drops, and how many PACKET messages it was asked about."""

    def __init__(self, rate: float, burst: int, seed: int):
        from facecast.net.receiver import LossModel

        self.model = LossModel(rate, burst, seed)
        self.asked = 0

    def drop(self, envelope=None) -> bool:
        self.asked += 1
        return self.model.drop(envelope)

    @property
    def dropped(self) -> int:
        return self.model.dropped


def _serve_and_play(model_path, stream: Path, settings: NetSettings, seed: int, seconds: float,
                    folder: Path, sound=None) -> _Played:
    """``facecast serve`` the stream once on loopback (with the sound of the media file
    ``sound``, if it has one) and play it here; what was shown."""
    from facecast.net.audio import has_audio
    from facecast.net.sockets import NetError
    from facecast.player.playback import Player

    extra = ("--audio-from", sound) if sound is not None and has_audio(sound) else ()
    serve = start_command(facecast_command(
        "serve", model_path, stream, "--bind", LOOPBACK, "--full-model", "--json",
        "--warmup", settings.warmup_s, "--wire-delay", settings.wire_delay_ms, *extra), "serve", folder)
    # Always a loss model (rate 0 drops nothing): it counts the PACKET messages.
    loss = _CountingLoss(settings.loss, settings.burst, seed)
    died = threading.Event()
    threading.Thread(target=_watch, args=(serve.proc, died), daemon=True,
                     name="facecast-eval-net-serve").start()
    try:
        player = Player(serve.info["bound"], str(model_path), folder / "cache", settings.interp,
                        settings.jitter, loss=loss, render=settings.render, log=lambda text: None)
        player.keep_frames = True
        arrivals = _record_arrivals(player)
        # The clip, the warm-up and the buffers, with room for a loaded machine.
        summary = player.run(timeout_s=settings.warmup_s + 2 * seconds + 30.0, stop=died)
    finally:
        status = _wait_or_stop(serve.proc, 10.0)
    if status != 0:
        raise NetError(f"facecast serve {stream} exited with status {status}: {serve.tail()}")
    if not summary.get("frames"):
        raise NetError(f"{serve.info.get('bound')}: no frame played of {stream} "
                       f"({player.receiver.last_error or 'nothing received'})")
    shown, late = {}, 0
    samples = list(player.samples)[-len(player.shown):] if player.shown else []
    for (index, stream_time, concealed, due), frame in zip(_with_due(samples, arrivals), player.shown):
        if not math.isfinite(stream_time):
            continue                                 # holding between sessions
        pts = int(round(stream_time))
        if abs(stream_time - pts) > 1e-6:
            continue                                 # not a frame of the stream's own times
        shown.setdefault(pts, frame)
        got = arrivals.first.get(pts)
        if concealed and got is not None and due is not None and got > due:
            late += 1
    wire_seconds = None
    if summary.get("wire_kbps"):
        wire_seconds = 8 * summary.get("wire_bytes", 0) / 1000 / summary["wire_kbps"]
    return _Played(summary, shown, list(player.latencies_ms), late,
                   loss.asked, loss.dropped, status, wire_seconds)


class _Arrivals:
    """When each pts was first decoded, and each output frame's due time (the player's clock)."""

    def __init__(self):
        self.first: dict[int, float] = {}
        self.due: dict[int, float] = {}


def _record_arrivals(player) -> _Arrivals:
    """Wrap the player's timeline so that it records arrivals and due times: ``late_frames``
    needs both, and the player keeps neither per frame."""
    arrivals = _Arrivals()
    timeline = player.timeline
    add, pop = timeline.add, timeline.pop

    def recording_add(session, frame, send_us, arrival):
        arrivals.first.setdefault(int(frame.pts), arrival)
        return add(session, frame, send_us, arrival)

    def recording_pop():
        sample = pop()
        if sample is not None and math.isfinite(sample.due):
            arrivals.due[sample.index] = sample.due
        return sample

    timeline.add, timeline.pop = recording_add, recording_pop
    return arrivals


def _with_due(samples, arrivals: _Arrivals):
    for index, stream_time, concealed in samples:
        yield index, stream_time, concealed, arrivals.due.get(index)


def _watch(proc: subprocess.Popen, died) -> None:
    """Set ``died`` if ``proc`` fails (a serve that crashed ends the play at once)."""
    if proc.wait() != 0:
        died.set()


def _wait_or_stop(proc: subprocess.Popen, timeout_s: float) -> int:
    """Its exit status once it ends by itself within ``timeout_s``, else stopped."""
    try:
        return proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        stop_command(proc)
        return 0 if proc.returncode == -signal.SIGTERM else proc.returncode


def _sync_error(summary: dict) -> float | None:
    """The player's A/V sync error p99, for a stream with audio (see the module docstring)."""
    return summary.get("av_sync_ms_p99")       # present only for a stream with sound


def _percentile(values, q: float) -> float | None:
    return round(float(np.percentile(values, q)), 3) if len(values) else None


def _figures(model, model_path, root, settings: NetSettings, held_out: bool, rows: list,
             played: _Pool, exact: _Pool, latencies: list, totals: _Totals, seconds: float) -> dict:
    """The figures of ``facecast eval net`` from the clips' sums."""
    duration = totals.periods / totals.rate
    psnr, lossless = played.psnr(), exact.psnr()
    c = totals.counts
    return {
        "model": str(model_path),
        "model_id": model.model_id,
        "corpus": str(root),
        "clips": len(rows),
        "held_out": held_out,
        "frames": c.get("frames", 0),
        "frames_played": c.get("frames_played", 0),
        "kbps_target": settings.kbps,
        "kbps": round(8 * totals.stream_bytes / duration / 1000, 3),
        "wire_kbps": round(8 * totals.wire_bytes / totals.wire_seconds / 1000, 3)
        if totals.wire_seconds else None,
        "psnr_db": psnr,
        "psnr_lossless_db": lossless,
        "psnr_drop_db": round(lossless - psnr, 3) if psnr is not None and lossless is not None else None,
        "mouth_psnr_db": played.psnr("mouth"),
        "latency_ms_p50": _percentile(latencies, 50),
        "latency_ms_p99": _percentile(latencies, 99),
        "sync_error_ms_p99": max(totals.sync_p99) if totals.sync_p99 else None,
        "late_frames": c.get("late_frames", 0),
        "skipped_frames": c.get("skipped_frames", 0),
        "concealed_frames": c.get("concealed_frames", 0),
        "frames_not_shown": c.get("frames_not_shown", 0),
        "loss": {"rate": settings.loss, "burst": settings.burst, "seed": settings.seed,
                 "messages": totals.messages, "dropped": totals.dropped,
                 "applied": round(totals.dropped / totals.messages, 4) if totals.messages else 0.0,
                 "lost_packets": c.get("lost_packets", 0),
                 "undecodable_packets": c.get("undecodable_packets", 0),
                 "guessed_reference_packets": c.get("guessed_reference_packets", 0)},
        "settings": {"intra_s": settings.intra_s, "frames_per_packet": settings.frames_per_packet,
                     "wire_delay_ms": settings.wire_delay_ms, "jitter_frames": settings.jitter,
                     "interp": settings.interp, "warmup_s": settings.warmup_s,
                     "player_renders": settings.render, "plan": "two-pass",
                     "parameters": "landmarks"},
        "per_clip": rows,
        "seconds": round(seconds, 1),
    }
