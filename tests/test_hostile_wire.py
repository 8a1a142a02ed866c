"""A hostile peer cannot hang, crash or exhaust a receiver, relay or server (issue 17).

One test per case found by an attacker with hand-made but well-formed messages, each of
which failed on the code before the fix (see each docstring), and the stop tests: SIGTERM
ends ``facecast play``, ``relay`` and ``serve`` within a second, whatever they were fed.

(a) one packet whose pts jumps by 2**34 kept ``play`` at full CPU for ever (its
    catch-up loop never looked at the stop event): now the timeline re-anchors;
(b) a stream whose poses are scaled 400x made ``play`` allocate its canvas around the
    first face (5-30 GiB): now the canvas is clamped to MAX_CANVAS_PIXELS;
(c) a HEADER for the right model with more components or segments than it has stopped
    the receiver (the Decoder's error escaped ``Receiver.handle``): now it is dropped
    and counted (``unfit_headers``) and the next fitting HEADER is taken;
(d) a model file whose hash is right but which does not load stayed in the cache and
    was parsed again at every HEADER: now it is deleted and never parsed again; and a
    relay whose upstream is not tcp:// died at the first HEADER naming a model service;
keygen: the secret key file is created 0600 (zmq.auth wrote it with the umask's mode).

Everything runs on 127.0.0.1 or ipc:// in a temporary folder; subprocesses are started
with an address-space limit (RLIMIT_AS) so that the code before the fix fails with a
MemoryError instead of taking the machine's memory.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import resource
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zmq

from cli_helpers import time_limit

from facecast.net import wire
from facecast.net.loopback import ModelService, encode, moving_params, reference_decode, running
from facecast.net.publisher import Publisher
from facecast.net.receiver import Receiver
from facecast.net.relay import Relay
from facecast.player import playback
from facecast.player.playback import Player

# The limits (spec/wire.md, "Limits"); read with defaults so this file also runs, and
# fails on its assertions, against the code before them.
MAX_CANVAS_PIXELS = getattr(playback, "MAX_CANVAS_PIXELS", 1 << 21)

FPS = 25.0
N_FRAMES = 50
ADDRESS_SPACE = 6 << 30          # RLIMIT_AS of the subprocesses (the old canvas asked 5-30 GiB)
PEAK_RSS = 1 << 30               # what a hostile case may cost a subprocess at most


@pytest.fixture(autouse=True)
def deadline():
    with time_limit(40):
        yield


@pytest.fixture(scope="module")
def stream(loaded):
    """Every packet intra (any one decodes alone), one frame each."""
    pose, c = moving_params(loaded, N_FRAMES, seed=3)
    header, packets = encode(loaded, pose, c, kbps=8.0, intra_seconds=0.04)
    assert all(p.intra for p in packets)
    return header, packets


# ---------------------------------------------------------------- a broadcast the test controls


class Broadcast:
    """A PUB socket sending a looped stream in real time (a HEADER before every packet), into
    which the test injects its own messages at the right counter."""

    def __init__(self, header, packets, endpoint="tcp://127.0.0.1:*", model_port=0, session=7):
        self.header_bytes = header.to_bytes() if hasattr(header, "to_bytes") else bytes(header)
        self.packets = [bytes(p) for p in packets]
        self.periods = packets[-1].pts + packets[-1].n_frames
        self.model_port, self.session = model_port, session
        self.pub = zmq.Context.instance().socket(zmq.PUB)
        self.pub.setsockopt(zmq.LINGER, 0)
        self.pub.bind(endpoint)
        self.endpoint = self.pub.getsockopt_string(zmq.LAST_ENDPOINT)
        self.counter = 0
        self._inject: list = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def env(self, kind, pts_offset=0, counter=None, session=None):
        return wire.Envelope(kind, self.session if session is None else session,
                             self.counter if counter is None else counter, time.time_ns() // 1000, pts_offset)

    def header_message(self, header_bytes=None, pts_offset=0, model_port=None):
        return wire.build_header_message(self.env(wire.HEADER, pts_offset), header_bytes or self.header_bytes,
                                         {"model_port": self.model_port if model_port is None else model_port})

    def inject(self, make):
        """``make(broadcast, pts_offset)`` -> messages, sent by the sending thread before its next
        packet; every PACKET among them takes the next counter."""
        with self._lock:
            self._inject.append(make)

    def _run(self):
        start, k = time.monotonic(), 0
        while not self._stop.is_set():
            with self._lock:
                makes, self._inject = self._inject, []
            offset = (k // len(self.packets)) * self.periods
            for make in makes:
                for msg in make(self, offset):
                    self.pub.send_multipart(msg)
                    if len(msg) == 2 and msg[0][:4] == wire.TOPIC and msg[0][5:6] == bytes([wire.PACKET]):
                        self.counter += 1
            self.pub.send_multipart(self.header_message(pts_offset=offset))
            self.pub.send_multipart(wire.build_packet_message(self.env(wire.PACKET, offset),
                                                              self.packets[k % len(self.packets)]))
            self.counter += 1
            k += 1
            time.sleep(max(0.0, start + k / FPS - time.monotonic()))

    def close(self):
        self._stop.set()
        self._thread.join(5)
        self.pub.close(0)


# ---------------------------------------------------------------- subprocesses


def _limit_memory():
    resource.setrlimit(resource.RLIMIT_AS, (ADDRESS_SPACE, ADDRESS_SPACE))


class Command:
    """``python -m facecast ARGS`` with its stderr in a file, waited for with its own rusage."""

    def __init__(self, args, tmp_path: Path, name: str):
        self.err_path = tmp_path / f"{name}.stderr"
        self.out_path = tmp_path / f"{name}.stdout"
        env = dict(os.environ, PYTHONUNBUFFERED="1", OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
        with open(self.err_path, "wb") as err, open(self.out_path, "wb") as out:
            self.proc = subprocess.Popen([sys.executable, "-m", "facecast", *map(str, args)],
                                         stdin=subprocess.DEVNULL, stdout=out, stderr=err, env=env,
                                         preexec_fn=_limit_memory)
        self.rusage = None
        self.returncode = None

    @property
    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace")

    @property
    def stdout(self) -> str:
        return self.out_path.read_text(errors="replace")

    def wait_for(self, text: str, timeout: float = 20.0) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if text in self.stderr:
                return
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        self.kill()
        pytest.fail(f"never saw {text!r}; stderr:\n{self.stderr[-3000:]}")

    def _reap(self, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while True:
            pid, status, usage = os.wait4(self.proc.pid, os.WNOHANG)
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
                self.proc.returncode = self.returncode
                self.rusage = usage
                return True
            if time.monotonic() >= end:
                return False
            time.sleep(0.01)

    def wait(self, timeout: float) -> int:
        if not self._reap(timeout):
            self.kill()
            pytest.fail(f"did not end within {timeout} s; stderr:\n{self.stderr[-3000:]}")
        return self.returncode

    def stop_within(self, seconds: float = 1.0, sig=signal.SIGTERM) -> float:
        """Send ``sig``; the command must end within ``seconds`` with a clean last line.

        ``seconds`` is for a machine with a core to spare; on a loaded one (load average
        above the core count, as on a shared CI runner) a process gets only its share of
        a core, so the allowance grows by that factor."""
        share = max(1.0, os.getloadavg()[0] / (os.cpu_count() or 1))
        seconds *= share
        sent = time.monotonic()
        self.proc.send_signal(sig)
        ended = self._reap(seconds)
        took = time.monotonic() - sent
        if not ended:
            self.kill()
            pytest.fail(f"{sig.name} not honoured within {seconds:.1f} s (load share {share:.1f}); stderr:\n{self.stderr[-2000:]}")
        err = self.stderr
        assert "Traceback" not in err, err[-3000:]
        lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("{")]
        assert lines and lines[-1].startswith("facecast:"), err[-2000:]
        assert f"stopped by {sig.name}" in err, err[-2000:]
        print(f"{self.err_path.stem}: {sig.name} -> exit in {took:.3f} s")
        return took

    def peak_rss_bytes(self) -> int:
        return self.rusage.ru_maxrss * 1024          # Linux: kilobytes

    def kill(self):
        if self.proc.poll() is None and self.returncode is None:
            self.proc.kill()
            self._reap(5)


@pytest.fixture()
def commands():
    started: list[Command] = []
    yield started
    for cmd in started:
        cmd.kill()


def _summary(cmd: Command) -> dict:
    lines = [ln for ln in cmd.stdout.splitlines() if ln.startswith("{")]
    assert lines, cmd.stderr[-2000:]
    return json.loads(lines[-1])


# ---------------------------------------------------------------- (a) a pts jump of 2**34


def test_a_a_pts_jump_of_2_34_reanchors_and_sigterm_ends_play(model_file, stream, tmp_path, commands):
    """Before: the display clock's anchor moved 2**34 frames into the past and the catch-up
    loop skipped them one at a time without looking at the stop event: SIGTERM ignored."""
    header, packets = stream
    cast = Broadcast(header, packets)
    try:
        play = Command(["play", "--connect", cast.endpoint, "--model", model_file, "--json"], tmp_path, "play")
        commands.append(play)
        play.wait_for("playing: first frame")
        jump = 1 << 34

        def hostile(b, offset):
            return [wire.build_packet_message(b.env(wire.PACKET, offset + jump), b.packets[0])]
        cast.inject(hostile)
        time.sleep(0.6)                                # the jump decoded, the stream goes on
        play.stop_within(1.0)
    finally:
        cast.close()
    assert play.returncode == 0, play.stderr[-2000:]
    summary = _summary(play)
    assert summary["reanchored_gaps"] >= 1 and summary["frames"] > 0
    assert summary["decoded_frames"] > 0


def test_a_the_timeline_reanchors_at_a_huge_jump_without_owing_its_frames():
    from facecast.params import FrameParams
    from facecast.player import timeline
    from facecast.player.timeline import Timeline
    MAX_PTS_GAP = getattr(timeline, "MAX_PTS_GAP", 250)
    from facecast.plugins.interpolation import interpolators

    tl = Timeline(interpolators.get("linear"), 25.0)
    for pts in range(5):
        tl.add(1, FrameParams.of_vector(pts, np.array([pts, 0.0, 1.0])), 0, pts / 25)
    for _ in range(3):
        tl.pop()
    tl.add(1, FrameParams.of_vector(5 + (1 << 34), np.array([5.0, 0.0, 1.0])), 0, 0.2)
    assert tl.due_time() == pytest.approx(0.2 + 3 / 25)          # not 2**34 frames ago
    assert tl.reanchored_gaps == 1
    assert tl.pop().stream_time == 5 + (1 << 34)
    tl.add(1, FrameParams.of_vector(6, np.array([6.0, 0.0, 1.0])), 0, 0.24)     # and back
    assert tl.reanchored_gaps == 2 and tl.pop().stream_time == 6
    tl.add(1, FrameParams.of_vector(7 + MAX_PTS_GAP - 5, np.array([0.0, 0.0, 1.0])), 0, 0.3)
    assert tl.reanchored_gaps == 2                                 # within the limit: jitter, kept


# ---------------------------------------------------------------- (b) a pose scaled 400x


def _scaled_header(header, factor: float):
    """The same header with the pose scale (a, b) steps ``factor`` times larger: every decoded
    a and b is ``factor`` times the true one (the step codes count eighths of an octave)."""
    codes = list(header.pose_step_codes)
    up = round(8 * np.log2(factor))
    codes[0] += up
    codes[1] += up
    return dataclasses.replace(header, pose_step_codes=tuple(codes))


def test_b_a_first_pose_scaled_400x_is_clamped_and_play_stays_under_1_gb(model_file, loaded, stream,
                                                                          tmp_path, commands):
    """Before: the canvas was cropped around the first face whatever its size: some 20 GiB
    here (a MemoryError under this test's address-space limit, and a traceback)."""
    header, packets = stream
    hostile = _scaled_header(header, 400.0)
    from facecast.codec.bitstream import Decoder
    pose = Decoder(hostile, loaded).decode(bytes(packets[0]))[0].pose
    assert np.hypot(pose[0], pose[1]) > 300 * np.hypot(*moving_params(loaded, 1, seed=3)[0][0, :2])
    cast = Broadcast(hostile, packets)
    try:
        play = Command(["play", "--connect", cast.endpoint, "--model", model_file, "--frames", 10,
                        "--to", f"raw:{tmp_path / 'frames.rgb'}", "--json"], tmp_path, "play")
        commands.append(play)
        code = play.wait(30)
    finally:
        cast.close()
    assert code == 0, play.stderr[-3000:]
    assert "Traceback" not in play.stderr
    summary = _summary(play)
    w, h = summary["size"]
    assert summary["frames"] == 10 and summary["clamped_canvas"] == 1
    assert w * h <= MAX_CANVAS_PIXELS
    assert (tmp_path / "frames.rgb").stat().st_size == 10 * w * h * 3
    assert play.peak_rss_bytes() < PEAK_RSS, play.peak_rss_bytes()


def test_b_an_absurd_pose_is_not_drawn_and_the_last_image_is_shown(loaded):
    from facecast.params import FrameParams
    from types import SimpleNamespace

    player = Player("tcp://127.0.0.1:1", render=True, log=lambda text: None)
    player.receiver = SimpleNamespace(model=loaded, header=None)
    pose, c = moving_params(loaded, 1, seed=3)
    first = player._render(FrameParams(0, pose[0], c[0]))
    player.last_frame = first
    far = pose[0].copy()
    far[2] = 1e12                                  # a face a trillion pixels away
    assert player._render(FrameParams(1, far, c[0])) is first
    nan = pose[0].copy()
    nan[0] = np.nan
    assert player._render(FrameParams(2, nan, c[0])) is first
    assert player.absurd_poses == 2 and player.clamped_canvas == 0


# ---------------------------------------------------------------- (c) a header that does not fit


def _envelope(kind, counter, session=21, pts_offset=0):
    return wire.Envelope(kind, session, counter, 5, pts_offset)


def test_c_a_header_that_does_not_fit_the_model_is_dropped_and_counted(loaded, stream):
    """Before: Decoder(header, model)'s BitstreamError escaped Receiver.handle and stopped play."""
    from facecast.codec.bitstream import SegmentCoding

    header, packets = stream
    more_c = dataclasses.replace(header, rho_codes=header.rho_codes + (0,) * (loaded.t_combined + 1 - header.n_c))
    more_segments = dataclasses.replace(header, segments=(SegmentCoding(100, (0, 0)),))
    assert more_c.n_c > loaded.t_combined and not getattr(loaded, "segments", ())
    expected = reference_decode(header, packets, loaded)
    receiver = Receiver(lambda h, info: loaded)

    def header_msg(h, k):
        return wire.build_header_message(_envelope(wire.HEADER, k), h.to_bytes(), {})

    def packet_msg(k):
        return wire.build_packet_message(_envelope(wire.PACKET, k), bytes(packets[k]))

    got = []
    for h in (more_c, more_segments):                      # no decoder yet: both dropped
        assert receiver.handle(header_msg(h, 0), 0.0) == []
    assert receiver.stats["unfit_headers"] == 2 and receiver.decoder is None
    assert "n_c" in receiver.last_error or "n_segments" in receiver.last_error
    got += receiver.handle(packet_msg(0), 0.0)             # waits for a header that fits
    receiver.handle(header_msg(header, 1), 0.0)            # the next fitting header is taken
    got += receiver.handle(packet_msg(1), 0.0)
    receiver.handle(header_msg(more_c, 2), 0.0)            # mid-stream: dropped, decoding goes on
    got += receiver.handle(packet_msg(2), 0.0)
    receiver.handle(header_msg(more_segments, 3), 0.0)
    got += receiver.handle(packet_msg(3), 0.0)
    assert receiver.stats["unfit_headers"] == 4 and receiver.stats["waiting_packets"] == 1
    assert [r.frame.pts for r in got] == [1, 2, 3]
    for r in got:
        np.testing.assert_allclose(r.frame.vector, expected[r.frame.pts], atol=1e-12)
    assert receiver.stats["internal_errors"] == 0


def test_c_a_header_at_a_rate_the_player_cannot_show_is_unfit(loaded, stream):
    from fractions import Fraction

    header, packets = stream
    player = Player("tcp://127.0.0.1:1", render=False, log=lambda text: None)
    player._models[loaded.model_id] = loaded
    fast = dataclasses.replace(header, rate=Fraction(65535, 1))
    player.feed(wire.build_header_message(_envelope(wire.HEADER, 0), fast.to_bytes(), {}), 0.0, 0.0)
    assert player.receiver.decoder is None and player.receiver.stats.get("unfit_headers") == 1
    player.feed(wire.build_header_message(_envelope(wire.HEADER, 0), header.to_bytes(), {}), 0.0, 0.0)
    assert player.receiver.decoder is not None


# ---------------------------------------------------------------- (d) a model that does not load


def _junk_model() -> tuple[str, bytes]:
    """Bytes that pass the wire's hash check (they end in their own SHA-256) but are no model."""
    body = b"FCMD" + bytes(range(256)) * 8
    digest = hashlib.sha256(body).digest()
    return digest[:16].hex(), body + digest


def test_d_a_model_that_does_not_load_is_deleted_and_never_parsed_again(model_file, loaded, stream,
                                                                         tmp_path, monkeypatch):
    """Before: the file stayed in the cache and load_model parsed it again at every HEADER."""
    import facecast.model.modelio as modelio

    header, packets = stream
    junk_id, junk = _junk_model()
    service = ModelService({junk_id: junk, loaded.model_id: model_file.read_bytes()})
    junk_header = dataclasses.replace(header, model_id=junk_id)
    cast = Broadcast(junk_header, packets, model_port=service.port)
    loads = []
    real_load = modelio.load_model

    def counting_load(path, *args, **kwargs):
        loads.append(Path(path).name)
        return real_load(path, *args, **kwargs)
    monkeypatch.setattr(modelio, "load_model", counting_load)
    cache = tmp_path / "cache"
    player = Player(cast.endpoint, cache_dir=cache, render=False, log=lambda text: None, skip_late=None)
    stop = threading.Event()
    done = {}
    thread = threading.Thread(target=lambda: done.update(player.run(timeout_s=20, stop=stop)), daemon=True)
    thread.start()
    try:
        end = time.monotonic() + 10
        while player.receiver.stats["headers"] < 8 and time.monotonic() < end:
            time.sleep(0.05)
        time.sleep(0.2)
        assert not (cache / f"{junk_id}.fcm").exists(), "the bad model must be deleted from the cache"
        assert sum(junk_id in name for name in loads) == 1, loads
        assert player.bad_models == 1 and player.bad_model_headers >= 5
        assert service.requests >= 1
        requests = service.requests
        cast.header_bytes = header.to_bytes()          # now the stream names the real model
        end = time.monotonic() + 10
        while player.receiver.stats["decoded_frames"] < 10 and time.monotonic() < end:
            time.sleep(0.05)
    finally:
        stop.set()
        thread.join(10)
        cast.close()
        service.close()
    assert done["decoded_frames"] >= 10 and done["bad_models"] == 1
    assert sum(junk_id in name for name in loads) == 1, loads
    assert service.requests > requests                     # the real model was fetched after it
    assert done["model_errors"] >= 5 and done["internal_errors"] == 0


def test_d_a_relay_with_an_ipc_upstream_keeps_forwarding(model_file, stream, tmp_path):
    """Before: the relay asked endpoint_host() of its ipc:// upstream for the model service's
    host, and the NetError killed it at the first HEADER; the player behind it got nothing."""
    header, packets = stream
    pub = Publisher(model_file, f"ipc://{tmp_path}/pub.ipc", model_bind="tcp://127.0.0.1:*")
    assert pub.model_port != 0
    from facecast.net.loopback import source_of
    relay = Relay(f"ipc://{tmp_path}/pub.ipc", "tcp://127.0.0.1:*", cache_dir=tmp_path / "relay-cache")
    player = Player(relay.endpoint, model_path=str(model_file), render=False, log=lambda text: None,
                    skip_late=None)
    with running(relay):
        with running(pub, source_of(header, packets), loop=True, speed=4.0):
            result = player.run(frames=20, timeout_s=15)
        stats = dict(relay.stats)
    assert result["frames"] == 20 and result["decoded_frames"] > 0
    assert stats["forwarded"] > 0 and stats["fetch_errors"] >= 1 and stats["internal_errors"] == 0


# ---------------------------------------------------------------- keygen


def test_keygen_creates_the_secret_key_0600_and_never_overwrites(tmp_path, monkeypatch, capsys):
    """Before: zmq.auth.create_certificates wrote the secret key with open(path, "w"): the
    umask's mode (0644 under the usual 022, 0666 under 000), readable by every user."""
    import builtins

    import zmq.auth

    from facecast.cli.main import main

    created = {}
    real_os_open, real_open = os.open, builtins.open

    def os_open(path, flags, mode=0o777, *args, **kwargs):
        if flags & os.O_CREAT and not os.path.exists(path):
            created[os.fspath(path)] = ("os.open", flags, mode)
        return real_os_open(path, flags, mode, *args, **kwargs)

    def open_(file, mode="r", *args, **kwargs):
        if isinstance(file, (str, os.PathLike)) and ("w" in mode or "x" in mode or "a" in mode) \
                and not os.path.exists(file):
            created[os.fspath(file)] = ("open", mode, None)
        return real_open(file, mode, *args, **kwargs)
    monkeypatch.setattr(os, "open", os_open)
    monkeypatch.setattr(builtins, "open", open_)
    old_umask = os.umask(0)                             # the most permissive: only the mode given counts
    try:
        assert main(["keygen", str(tmp_path / "keys"), "broadcaster"]) == 0
    finally:
        os.umask(old_umask)
        monkeypatch.undo()
    out = json.loads(capsys.readouterr().out)
    secret, public = Path(out["secret"]), Path(out["public"])
    how, flags, mode = created[str(secret)]
    assert how == "os.open" and flags & os.O_EXCL and mode == 0o600, created[str(secret)]
    assert secret.stat().st_mode & 0o777 == 0o600
    assert public.stat().st_mode & 0o077 in (0o044, 0o000)      # public: readable, never writable by others
    pub_key, sec_key = zmq.auth.load_certificate(str(secret))
    assert sec_key is not None and zmq.auth.load_certificate(str(public)) == (pub_key, None)
    assert zmq.curve_public(sec_key) == pub_key
    before = secret.read_bytes()
    assert main(["keygen", str(tmp_path / "keys"), "broadcaster"]) == 2      # never overwritten
    assert "already exists" in capsys.readouterr().err and secret.read_bytes() == before
    assert main(["keygen", str(tmp_path / "keys"), "../escape"]) == 2


# ---------------------------------------------------------------- SIGTERM within a second


def test_sigterm_ends_play_while_a_model_service_never_answers(stream, tmp_path, commands):
    """Before: the model fetch waited 3 s three times (9 s) in the player's only thread."""
    header, packets = stream
    service = ModelService({}, silent=True)
    cast = Broadcast(header, packets, model_port=service.port)
    try:
        play = Command(["play", "--connect", cast.endpoint, "--cache", tmp_path / "cache", "--json"],
                       tmp_path, "play")
        commands.append(play)
        play.wait_for("fetching model")
        end = time.monotonic() + 10
        while service.requests == 0 and time.monotonic() < end:
            time.sleep(0.02)
        assert service.requests >= 1
        play.stop_within(1.0)
    finally:
        cast.close()
        service.close()
    assert play.returncode == 0


def test_sigterm_and_sigint_end_relay_under_hostile_input(model_file, stream, tmp_path, commands):
    header, packets = stream
    silent = ModelService({}, silent=True)
    cast = Broadcast(header, packets, model_port=silent.port)
    try:
        for sig in (signal.SIGTERM, signal.SIGINT):
            relay = Command(["relay", "--connect", cast.endpoint, "--bind", "tcp://127.0.0.1:*",
                             "--cache", tmp_path / "relay-cache", "--json"], tmp_path, f"relay-{sig.name}")
            commands.append(relay)
            relay.wait_for('"bound"')
            info = json.loads(next(ln for ln in relay.stderr.splitlines() if ln.startswith("{")))
            ctx = zmq.Context.instance()
            # Downstream: a subscriber that never reads, and model requests that never read replies.
            lazy = ctx.socket(zmq.SUB)
            lazy.setsockopt(zmq.LINGER, 0)
            lazy.setsockopt(zmq.RCVBUF, 4096)
            lazy.setsockopt(zmq.SUBSCRIBE, b"")
            lazy.connect(info["bound"])
            greedy = ctx.socket(zmq.DEALER)
            greedy.setsockopt(zmq.LINGER, 0)
            greedy.connect(info["model_service"])
            request = wire.ModelRequest(header.model_id, 0, 1 << 20).to_bytes()
            # Upstream: malformed messages, headers that do not parse, a jump, a new session.
            garbage = [[b"FCNW" + os.urandom(28)], [b"junk"], [bytes(32)] * 4,
                       wire.build_header_message(cast.env(wire.HEADER), b"\x00" * 60, {}),
                       wire.build_header_message(cast.env(wire.HEADER, session=99), os.urandom(100),
                                                 {"model_port": silent.port})]
            cast.inject(lambda b, offset: garbage * 50)
            for _ in range(200):
                greedy.send_multipart([b"", request])
                greedy.send_multipart([b"", b"x" * 36])
            time.sleep(0.8)
            relay.stop_within(1.0, sig)
            lazy.close(0)
            greedy.close(0)
            assert relay.returncode == 0, relay.stderr[-2000:]
            stats = _summary(relay)
            assert stats["forwarded"] > 0 and stats["malformed"] > 0 and stats["internal_errors"] == 0
    finally:
        cast.close()
        silent.close()


def test_sigterm_ends_serve_in_a_long_wait_and_under_a_request_flood(model_file, tmp_path, commands):
    """Before: serve's waits between packets (here a 60 s warm-up) never looked at the stop event."""
    from facecast.codec.bitstream import write_stream
    from facecast.model.modelio import load_model

    model = load_model(model_file)
    pose, c = moving_params(model, 10, seed=4)
    header, packets = encode(model, pose, c, kbps=4.0, intra_seconds=0.2)
    path = tmp_path / "s.fcs"
    write_stream(path, header, packets)
    serve = Command(["serve", model_file, path, "--bind", "tcp://127.0.0.1:*", "--loop", "--warmup", 60,
                     "--json"], tmp_path, "serve")
    commands.append(serve)
    serve.wait_for('"bound"')
    info = json.loads(next(ln for ln in serve.stderr.splitlines() if ln.startswith("{")))
    greedy = zmq.Context.instance().socket(zmq.DEALER)
    greedy.setsockopt(zmq.LINGER, 0)
    greedy.connect(info["model_service"])
    for _ in range(300):
        greedy.send_multipart([b"", wire.ModelRequest(info["model_id"], 0, 1 << 20).to_bytes()])
    time.sleep(0.5)
    serve.stop_within(1.0)
    greedy.close(0)
    assert serve.returncode == 0
    assert serve.peak_rss_bytes() < PEAK_RSS


# ---------------------------------------------------------------- the live view against hostile clients


@pytest.fixture()
def view(monkeypatch):
    from facecast.player import liveview
    monkeypatch.setattr(liveview, "REQUEST_TIMEOUT", 0.5, raising=False)
    monkeypatch.setattr(liveview, "REQUEST_DEADLINE", 1.5, raising=False)
    monkeypatch.setattr(liveview, "MAX_STREAMS", 2, raising=False)
    v = liveview.LiveView(0)
    v.update(np.zeros((16, 16, 3), np.uint8), {"state": "playing"})
    yield v
    v.close()


def _talk(port: int, data: bytes, wait: float, trickle: float | None = None) -> tuple[bytes, float]:
    """Send ``data`` (a byte every ``trickle`` s if given); (what came back, seconds until closed)."""
    import socket
    start = time.monotonic()
    got = b""
    with socket.create_connection(("127.0.0.1", port), timeout=wait) as sock:
        try:
            if trickle is None:
                sock.sendall(data)
            else:
                for b in data:
                    sock.send(bytes([b]))
                    time.sleep(trickle)
            while True:
                chunk = sock.recv(65536)
                if not chunk:
                    break
                got += chunk
        except OSError:
            pass
    return got, time.monotonic() - start


def test_the_live_view_closes_silent_and_trickling_clients(view):
    """Before: no timeout at all: a client that sent nothing (or a byte a second) held its
    thread for ever."""
    got, took = _talk(view.port, b"", wait=5.0)
    assert took < 2.0                                       # REQUEST_TIMEOUT, patched to 0.5 s
    got, took = _talk(view.port, b"GET / HTTP/1.1\r\nX-Slow: " + b"a" * 100, wait=8.0, trickle=0.2)
    assert took < 4.0                                       # REQUEST_DEADLINE, patched to 1.5 s
    assert _talk(view.port, b"GET /state.json HTTP/1.0\r\n\r\n", wait=5.0)[0].startswith(b"HTTP/1.0 200")


def test_the_live_view_answers_every_request_with_a_status_line_and_bounds_its_streams(view, capfd):
    """Before: a request line saying HTTP/0.9 was answered with a bare body, and any number of
    MJPEG streams could be held open."""
    for request in (b"DELETE / HTTP/0.9\r\n\r\n", b"GET /../../etc/passwd HTTP/0.9\r\n\r\n",
                    b"G\x00T / HTTP/1.1\r\n\r\n", b"POST /state.json HTTP/1.1\r\nContent-Length: 99\r\n\r\n"):
        got = _talk(view.port, request, wait=5.0)[0]
        assert got.startswith(b"HTTP/1."), (request, got[:80])
    import socket
    streams = []
    for _ in range(2):
        s = socket.create_connection(("127.0.0.1", view.port), timeout=5)
        s.sendall(b"GET /stream.mjpg HTTP/1.1\r\n\r\n")
        assert s.recv(64).startswith(b"HTTP/1.0 200")
        streams.append(s)
    try:
        got = _talk(view.port, b"GET /stream.mjpg HTTP/1.1\r\n\r\n", wait=5.0)[0]
        assert got.startswith(b"HTTP/1.0 503"), got[:80]
    finally:
        for s in streams:
            s.close()
    time.sleep(1.5)                  # no frame comes, yet the server sees the viewers leave
    s = socket.create_connection(("127.0.0.1", view.port), timeout=5)
    try:
        s.sendall(b"GET /stream.mjpg HTTP/1.1\r\n\r\n")
        assert s.recv(64).startswith(b"HTTP/1.0 200")
    finally:
        s.close()
    assert "Traceback" not in capfd.readouterr().err
