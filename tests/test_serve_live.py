"""Live sources for ``facecast serve`` (net/sources.py) and video tracked live on loopback.

A video file is read at its own rate and loops with its pts going on; an HTTP URL
(served here on 127.0.0.1) is a file too; a UDP stream (written here on 127.0.0.1 with
PyAV) is live: taken as it arrives, and ``--loop`` on it, or on a capture device, is an
error. There is no camera here: the v4l2 path is tested up to opening the device.
The tracked source keeps a frame budget: a tracker slower than the video makes the delay
from capture to send bounded (fits skipped, counted), never growing.
"""

from __future__ import annotations

import functools
import socket
import threading
import time
from http.server import SimpleHTTPRequestHandler

import av
import numpy as np
import pytest
import zmq
from cli_helpers import run_cli, time_limit
from facecast.corpus.reader import iter_video
from facecast.net import wire
from facecast.net.publisher import Publisher, tracked_video_source
from facecast.net.sources import Capture, SourceError, open_source, source_kind
from facecast.track import tracker as tracker_module

from facecast.http import BoundedServer


@pytest.fixture(autouse=True)
def deadline():
    with time_limit(60):
        yield


@pytest.fixture(scope="module")
def clip(synthetic_corpus):
    """A held-out synthetic clip (lossless mkv, 30 frames at 25 fps) and its frames."""
    c = synthetic_corpus.clips[-1]
    return c.video, list(iter_video(c))


def _take(source, n, stop=None):
    out = []
    for frame in source.frames(stop):
        out.append(frame)
        if len(out) == n:
            break
    source.close()
    return out


# ---------------------------------------------------------------- sources


def test_a_file_is_read_at_its_own_rate(clip):
    path, images = clip
    source = open_source(str(path), speed=4.0)
    assert source.kind == "file" and not source.live and source.rate == 25
    t0 = time.monotonic()
    frames = _take(source, 12)
    elapsed = time.monotonic() - t0
    period = 1 / (25 * 4.0)
    # Each frame is captured at its due time, and none is handed over before it.
    np.testing.assert_allclose(np.diff([f.time for f in frames]), period, rtol=1e-9)
    assert elapsed >= 11 * period - 1e-3
    for f in frames:
        np.testing.assert_array_equal(f.image, images[f.index])


def test_a_looped_file_starts_again_with_its_pts_going_on(clip):
    path, images = clip
    n = len(images)
    frames = _take(open_source(str(path), loop=True, speed=50.0), 2 * n + 3)
    assert [f.index for f in frames] == list(range(2 * n + 3))
    for f in frames:
        np.testing.assert_array_equal(f.image, images[f.index % n])
    assert len(_take(open_source(str(path), speed=50.0), 10 * n)) == n     # no loop: the clip once


def test_source_kinds_from_the_argument():
    assert source_kind("/dev/video0") == "device" and source_kind("/dev/video12") == "device"
    assert source_kind("rtsp://cam.local/live") == "url" and source_kind("http://x/y.mp4") == "url"
    assert source_kind("clip.mpg") is None and source_kind("/dev/videos/a.mp4") is None


def test_loop_on_a_capture_device_or_a_live_url_is_an_error_naming_it():
    with pytest.raises(SourceError, match=r"--loop: /dev/video7 is a capture device"):
        open_source("/dev/video7", loop=True)
    with pytest.raises(SourceError, match=r"--loop: rtsp://cam.local:8554/live is a live stream"):
        open_source("rtsp://user:secret@cam.local:8554/live", loop=True)


def test_a_missing_capture_device_is_named(tmp_path):
    with pytest.raises(SourceError, match=r"^/dev/video97: no such capture device"):
        open_source("/dev/video97")


def test_an_unsupported_url_scheme_is_refused():
    with pytest.raises(SourceError, match=r"unsupported URL scheme 'gopher'"):
        open_source("gopher://127.0.0.1/clip")


def test_a_url_that_does_not_answer_is_an_error_naming_it():
    with socket.socket() as s:                  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(SourceError, match=rf"^http://127.0.0.1:{port}/clip.mkv: cannot open"):
        open_source(f"http://127.0.0.1:{port}/clip.mkv")


@pytest.fixture()
def http_server(clip):
    """The clip's folder served over HTTP on 127.0.0.1."""
    path, _ = clip

    class Quiet(SimpleHTTPRequestHandler):
        def log_message(self, *args):
            pass

    server = BoundedServer(("127.0.0.1", 0), functools.partial(Quiet, directory=str(path.parent)),
                           8, b"HTTP/1.0 503 Service Unavailable\r\n\r\n")
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_port}/{path.name}"
    server.shutdown()
    server.server_close()


def test_a_file_over_http_is_a_file_played_at_its_rate_and_loops(clip, http_server):
    _, images = clip
    n = len(images)
    source = open_source(http_server, loop=True, speed=50.0)
    assert source.kind == "url" and not source.live and source.rate == 25
    frames = _take(source, n + 5)
    assert [f.index for f in frames] == list(range(n + 5))
    for f in frames:
        np.testing.assert_array_equal(f.image, images[f.index % n])


@pytest.fixture()
def udp_stream():
    """An MPEG-TS stream of gray frames sent at 25 fps to a UDP port on 127.0.0.1."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"udp://127.0.0.1:{port}"
    stop = threading.Event()

    def send():
        out = av.open(url + "?pkt_size=1316", "w", format="mpegts")
        stream = out.add_stream("mpeg2video", rate=25)
        stream.width, stream.height, stream.pix_fmt = 64, 48, "yuv420p"
        for i in range(500):
            if stop.is_set():
                break
            image = np.full((48, 64, 3), (i * 8) % 256, np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                out.mux(packet)
            time.sleep(0.04)
        out.close()

    thread = threading.Thread(target=send, daemon=True)
    thread.start()
    yield url
    stop.set()
    thread.join(5)


def test_a_udp_stream_is_live_taken_as_it_arrives(udp_stream):
    with pytest.raises(SourceError, match="is a live stream"):
        open_source(udp_stream, loop=True)
    source = open_source(udp_stream)
    assert source.kind == "url" and source.live and source.rate == 25
    stop = threading.Event()
    with Capture(source, stop) as capture:
        frames = []
        for frame in capture:
            frames.append(frame)
            if len(frames) == 10:
                stop.set()
    assert [f.index for f in frames] == list(range(10))
    assert all(f.image.shape == (48, 64, 3) for f in frames)
    # Capture times are arrival times: they increase, and none is in the future.
    times = [f.time for f in frames]
    assert times == sorted(times) and times[-1] <= time.monotonic()


def test_capture_drops_the_oldest_frame_when_nobody_takes_them(clip):
    path, images = clip
    source = open_source(str(path), speed=100.0)
    capture = Capture(source, max_frames=4)
    with capture:
        deadline = time.monotonic() + 10
        while not capture.finished() and time.monotonic() < deadline:
            time.sleep(0.01)
        frames = list(capture)
    assert capture.dropped == len(images) - 4
    assert [f.index for f in frames] == list(range(len(images) - 4, len(images)))


# ---------------------------------------------------------------- tracked live, on loopback


def _subscribe(endpoint: str) -> zmq.Socket:
    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.setsockopt(zmq.LINGER, 0)
    sub.connect(endpoint)
    return sub


def _serve(model_file, source, seconds: float):
    """Run a publisher of ``source`` for at most ``seconds``; (stats, the PACKET envelopes)."""
    pub = Publisher(model_file, "tcp://127.0.0.1:*")
    sub = _subscribe(pub.endpoint)
    stop = threading.Event()
    result = {}
    thread = threading.Thread(target=lambda: result.update(pub.run(source, stop=stop, warmup_s=0.3)),
                              daemon=True)
    thread.start()
    envelopes = []
    end = time.monotonic() + seconds
    try:
        while time.monotonic() < end and thread.is_alive():
            if sub.poll(50):
                msg = wire.parse_message(sub.recv_multipart())
                if msg.envelope.kind == wire.PACKET:
                    envelopes.append(msg.envelope)
        stop.set()
        thread.join(10)
        while sub.poll(50):
            msg = wire.parse_message(sub.recv_multipart())
            if msg.envelope.kind == wire.PACKET:
                envelopes.append(msg.envelope)
    finally:
        stop.set()
        pub.close()
        sub.close()
        source.close()
    return result, envelopes


def test_a_looped_video_is_tracked_live_with_its_pts_going_on(model_file, loaded, clip):
    path, images = clip
    stop = threading.Event()
    source = tracked_video_source(loaded, model_file, str(path), 4.0, 0.2, 1, loop=True,
                                  speed=2.0, max_delay_s=5.0, stop=stop)
    assert source.periods is None and source.live is not None
    stats, envelopes = _serve(model_file, source, seconds=1.6 * len(images) / 50 + 1.5)
    report = stats["tracking"]
    # Past the end of the clip: it looped, and each frame was sent, in order.
    assert report["frames"] > len(images) + 5
    counters = [e.counter for e in envelopes]
    assert counters == sorted(counters) and len(counters) >= len(images)
    assert 0 <= report["frames"] - stats["packets"] <= 1    # the last may be cut off by the stop
    assert report["fitted"] + report["fits_skipped"] == report["frames"]
    assert report["frames_lost"] <= 2            # the synthetic talker: tracked, not lost
    assert 0 < report["lag_ms_p50"] <= report["lag_ms_p99"] <= report["lag_ms_max"] < 5000 + 1000


def test_a_tracker_slower_than_the_video_keeps_a_bounded_delay(model_file, loaded, clip, monkeypatch):
    """Each fit takes 3 frame periods: without the budget the delay grows by 2 periods a
    frame (40 frames: 3.2 s); with it, late frames are skipped and it stays near the budget."""
    path, _ = clip
    period = 1 / 25
    real_track = tracker_module.Tracker.track

    def slow_track(self, frame, deadline=None):
        time.sleep(3 * period)
        return real_track(self, frame, deadline)

    monkeypatch.setattr(tracker_module.Tracker, "track", slow_track)
    budget = 0.1
    source = tracked_video_source(loaded, model_file, str(path), 4.0, 0.2, 1, loop=True,
                                  max_delay_s=budget)
    stats, _ = _serve(model_file, source, seconds=40 * period + 0.5)
    report = stats["tracking"]
    assert report["frames"] >= 30
    assert report["fits_skipped"] >= report["frames"] // 3
    assert report["late_share"] >= 0.3
    # Measured (a fitted frame is sent at least one slow fit after its capture) and bounded:
    # the budget, one slow fit and the first (detector) frame's catching up.
    assert 1000 * 3 * period <= report["lag_ms_max"] < 1000 * (budget + 3 * period) + 600


def test_serve_refuses_a_missing_capture_device_in_one_line(model_file, capsys):
    code, _, err = run_cli(["serve", model_file, "/dev/video97", "--bind", "tcp://127.0.0.1:*"], capsys)
    assert code == 2
    assert err.strip().splitlines()[-1].startswith("facecast: error: /dev/video97: no such capture device")
    assert "Traceback" not in err


def test_serve_refuses_loop_on_a_capture_device_in_one_line(model_file, capsys):
    code, _, err = run_cli(["serve", model_file, "/dev/video0", "--loop", "--bind", "tcp://127.0.0.1:*"],
                           capsys)
    assert code == 2
    assert "facecast: error: --loop: /dev/video0 is a capture device, which cannot start again" in err


def test_serve_refuses_a_bad_max_delay(model_file, capsys):
    code, _, err = run_cli(["serve", model_file, "clip.mpg", "--max-delay", "0", "--bind", "tcp://127.0.0.1:*"],
                           capsys)
    assert code == 2 and "--max-delay" in err


def test_the_model_is_handed_out_while_the_tracker_is_busy(model_file, loaded, clip, monkeypatch,
                                                            tmp_path):
    """Each fit takes a second: the model service answers in its own thread meanwhile
    (sending and serving in one loop, a receiver's 4-chunk fetch would wait a frame a chunk)."""
    from facecast.net.models import ModelCache, fetch_model

    path, _ = clip
    real_track = tracker_module.Tracker.track

    def slow_track(self, frame, deadline=None):
        time.sleep(1.0)
        return real_track(self, frame, deadline)

    monkeypatch.setattr(tracker_module.Tracker, "track", slow_track)
    source = tracked_video_source(loaded, model_file, str(path), 4.0, 0.2, 1, max_delay_s=5.0)
    pub = Publisher(model_file, "tcp://127.0.0.1:*")
    stop = threading.Event()
    thread = threading.Thread(target=pub.run, args=(source,), kwargs={"stop": stop}, daemon=True)
    thread.start()
    try:
        time.sleep(0.3)                                  # the first (slow) fit is under way
        t0 = time.monotonic()
        fetched = fetch_model(zmq.Context.instance(), pub.model_endpoint, loaded.model_id,
                              ModelCache(tmp_path / "cache"), timeout_s=5.0, tries=1)
        elapsed = time.monotonic() - t0
    finally:
        stop.set()
        thread.join(10)
        pub.close()
        source.close()
    assert fetched.read_bytes() == model_file.read_bytes()
    assert elapsed < 2.0          # 4 chunks on loopback; one a frame would take 3 s or more


def test_serve_tracks_a_looped_video_and_ends_on_sigterm_with_its_counts(model_file, clip, tmp_path):
    """The command itself: the start line says where the tracker's matrices came from, and
    SIGTERM ends it within a second or two with the tracking counts in its JSON."""
    import json
    import signal
    import subprocess
    import sys

    path, _ = clip
    proc = subprocess.Popen([sys.executable, "-m", "facecast", "serve", str(model_file), str(path),
                             "--bind", "tcp://127.0.0.1:*", "--loop", "--speed", "4", "--json"],
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stderr.readline()
        start = json.loads(line)
        assert start["live"] is True and start["rate"] == "25"
        assert start["fitting"].startswith(("computed", "read from"))
        time.sleep(1.5)                             # more than one pass of the clip at 4x
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
        ended = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert "stopped by SIGTERM" in err and "Traceback" not in err
    report = json.loads(out.strip().splitlines()[-1])["tracking"]
    assert report["frames"] > 30 and report["fitted"] >= 1
    assert ended < 5.0
