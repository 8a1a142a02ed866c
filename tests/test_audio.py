"""Sound in the broadcast (issue 16 part 5; spec/wire.md "Audio"; net/audio.py).

Round trip (Opus in, through the batcher and the wire, the same packets out at the same
pts), a stream without sound byte for byte as before, a receiver that predates AUDIO
dropping it and still showing the face, hostile AUDIO messages dropped naming the field,
an mp4 whose sound lasts as its pictures, a relay forwarding it, the live view serving
and (in Chromium) playing it, and A/V sync as a property of the timestamps: a click at
the instant of a video frame is heard within 40 ms of that frame, the real Publisher
run on a virtual clock and the display driven in 1 ms steps (no timing of this machine).
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass

import av
import numpy as np
import pytest
import zmq
from facecast.codec.bitstream import uleb128
from facecast.net import audio, wire
from facecast.net.batch import Batcher, timed_messages
from facecast.net.loopback import (
    encode,
    moving_params,
    reference_decode,
    running,
    source_of,
)
from facecast.net.publisher import Publisher
from facecast.net.receiver import Receiver
from facecast.player.playback import Player

RATE = 25
N_FRAMES = 75                       # a GRID clip's length: 3 s
NOW_MS = 1_700_000_000_150


@pytest.fixture(scope="module")
def stream(loaded):
    pose, c = moving_params(loaded, N_FRAMES, seed=5)
    return encode(loaded, pose, c, kbps=4.0, intra_seconds=0.5)


def clicks(seconds: float, at_s: list[float], n: int = 1920) -> np.ndarray:
    """Silence with a 1 kHz burst of ``n`` samples starting at each of ``at_s``."""
    pcm = np.zeros(round(seconds * audio.SAMPLE_RATE), np.int16)
    tone = (12000 * np.sin(2 * np.pi * 1000 * np.arange(n) / audio.SAMPLE_RATE)).astype(np.int16)
    for t in at_s:
        i = round(t * audio.SAMPLE_RATE)
        pcm[i:i + n] = tone[:len(pcm) - i]
    return pcm


def onsets(pcm: np.ndarray, threshold: int = 3000) -> list[int]:
    """The first sample of each loud stretch (bursts more than 0.2 s apart)."""
    loud = np.flatnonzero(np.abs(pcm.astype(np.int32)) > threshold)
    out = []
    for i in loud:
        if not out or i - out[-1] > 0.2 * audio.SAMPLE_RATE:
            out.append(int(i))
    return out


# ---------------------------------------------------------------- the message


def test_worked_example_is_the_spec_s():
    """spec/wire.md "Audio", the worked example, byte for byte."""
    msg = audio.audio_message(0x0102, 1_700_000_000_123, 48_000, [b"\xfc\x01\x02", b"\xfc\x03"])
    assert msg == [bytes.fromhex("f2 01 02 01 7b 68 80 f7 02 31 03 fc 01 02 fc 03")]
    parsed = wire.parse_message(msg, NOW_MS)
    assert parsed.envelope.kind == wire.AUDIO and parsed.version == 2
    a = parsed.audio
    assert (a.counter, a.send_us, a.pts, a.frame_samples) == (0x0102, 1_700_000_000_123_000, 48_000, 960)
    assert a.packets == (b"\xfc\x01\x02", b"\xfc\x03")


def _audio(pts=0, packets=(b"\xfc\x01",), fmt=None, raw_lengths=None, tail=b""):
    msg = bytearray(audio.audio_message(5, 0, pts, packets)[0])
    if fmt is not None:
        pos = 6 + len(uleb128(pts))
        msg[pos] = fmt
    return bytes(msg) + tail


@pytest.mark.parametrize("data, field", [
    (b"\xf2\x01" + bytes(6), "AUDIO: 8 bytes"),                                   # A1
    (b"\xf2\x01" + bytes(4) + b"\xff" * 7 + b"\x00", "AUDIO pts: longer"),         # A2
    (b"\xf2\x01" + bytes(4) + b"\xff\xff\xff\xff\xff\x7f\x31\x00", "AUDIO pts: 4398"),
    (_audio(fmt=0x60), "AUDIO format: frame code 6"),                             # A3
    (b"\xf2\x01" + bytes(4) + b"\x00\x31\x80\x80\x01", "AUDIO length: longer"),    # A4
    (b"\xf2\x01" + bytes(4) + b"\x00\x31\x00\xfc\xfc", "AUDIO length: 0"),
    (b"\xf2\x01" + bytes(4) + b"\x00\x31\xfc\x09" + bytes(1300), "AUDIO length: 1276"),
    (b"\xf2\x01" + bytes(4) + b"\x00\x30" + bytes(1276), "AUDIO packet: the last packet is 1276"),  # A5
    (b"\xf2\x01" + bytes(4) + b"\x00\x31\x02\xfc\xfc", "AUDIO packet: the last packet is 0"),
])
def test_hostile_audio_messages_are_dropped_naming_the_field(loaded, stream, data, field):
    with pytest.raises(wire.WireError, match=field):
        wire.parse_message([data], NOW_MS)
    # ... and a receiver counts and drops it, and goes on decoding the face.
    header, packets = stream
    receiver = Receiver(lambda h, i: loaded)
    messages = [wire.header_message(1, header.to_bytes(), {}, 0), [data]] + \
        [wire.packet_message(k, 0, [p]) for k, p in enumerate(packets)]
    got = [f for m in messages for f in receiver.handle(m, 0.0)]
    assert receiver.stats["malformed"] == 1 and field.split(":")[0] in receiver.last_error
    assert len(got) == N_FRAMES


def test_fuzz_parse_audio_raises_only_wire_errors():
    rng = np.random.default_rng(16)
    good = _audio(123456, [bytes(rng.integers(0, 256, 40, dtype=np.uint8)) for _ in range(6)])
    for _ in range(3000):
        data = bytearray(good[:int(rng.integers(2, len(good) + 1))])
        for _ in range(int(rng.integers(0, 4))):
            if len(data) > 2:
                data[int(rng.integers(2, len(data)))] = int(rng.integers(0, 256))
        data += bytes(rng.integers(0, 256, int(rng.integers(0, 3)), dtype=np.uint8))
        try:
            a = wire.parse_message([bytes(data)], NOW_MS).audio
        except wire.WireError:
            continue
        assert 1 <= len(a.packets) <= audio.MAX_AUDIO_PACKETS
        assert all(1 <= len(p) <= audio.MAX_AUDIO_PACKET_BYTES for p in a.packets)
        assert 0 <= a.pts <= audio.MAX_AUDIO_PTS


@pytest.mark.parametrize("kind_byte", [0x00, 0x02, 0x03, 0x11, 0x3F])
def test_every_other_kind_00_byte_stays_reserved(kind_byte):
    with pytest.raises(wire.WireError, match="envelope kind"):
        wire.parse_message([bytes([0xF2, kind_byte]) + _audio()[2:]], NOW_MS)


def test_builder_refuses_what_a_receiver_would_drop():
    for bad in ({"packets": []}, {"packets": [b""]}, {"packets": [bytes(1276)]},
                {"packets": [b"x"] * 17}, {"pts": -1}, {"pts": 1 << 40}, {"frame_samples": 1000}):
        kw = {"counter": 0, "send_ms": 0, "pts": 0, "packets": [b"x"]} | bad
        with pytest.raises(wire.WireError):
            audio.audio_message(**kw)


def test_audio_info_keys_survive_the_info_map_and_unknown_ones_do_not():
    info = {"model_port": 5, **audio.audio_info(16.0), "audio_future": 1}
    assert wire.parse_info(wire.encode_info(info)) == {"model_port": 5, **audio.audio_info(16.0)}


# ---------------------------------------------------------------- round trip, old receivers, no sound


def test_opus_round_trip_through_the_batcher_wire_and_receiver(loaded, stream):
    """The same Opus packets come out, at their pts, in order; the face decodes exactly."""
    header, packets = stream
    pcm = clicks(3.0, [0.5, 1.7])
    sent = list(audio.AudioFeed(pcm, 3 * audio.SAMPLE_RATE, kbps=16).take(3.0))
    assert [p for p, _ in sent] == [648 + 960 * i for i in range(len(sent))]    # the primed one left out
    assert len(sent) == 149
    batcher = Batcher(session=9, max_delay_ms=120, wall_ms=lambda: NOW_MS)
    messages = batcher.header(header.to_bytes(), audio.audio_info(16), 0.0)
    events = sorted([((p.pts + 1) / RATE, 0, p) for p in packets] +
                    [((pts + 960) / audio.SAMPLE_RATE, 1, (pts, data)) for pts, data in sent],
                    key=lambda e: (e[0], e[1]))
    for t, is_audio, item in events:
        if batcher.deadline() <= t:
            messages += batcher.flush(t)
        if is_audio:
            messages += batcher.audio(*item, t)
        else:
            messages += batcher.packet(bytes(item), item.intra, 0, t)
    messages += batcher.end(3.1)
    got_audio, frames = [], []
    receiver = Receiver(lambda h, i: loaded, wall_ms=lambda: NOW_MS)
    receiver.on_audio = got_audio.append
    for m in messages:
        frames += receiver.handle(m, 0.0)
    assert [(a.pts, a.data) for a in got_audio] == sent
    assert receiver.info["audio_codec"] == "opus" and receiver.info["audio_rate"] == 48000
    assert receiver.audio_stats["audio_lost"] == 0 and receiver.stats["malformed"] == 0
    reference = reference_decode(header, packets, loaded)
    assert {f.frame.pts: np.concatenate([f.frame.pose, f.frame.c]) for f in frames}.keys() == reference.keys()
    # Aggregated: 120 ms of 20 ms packets a message, so a handful of AUDIO messages a second.
    assert batcher.audio_stats["audio_messages"] <= 149 / 5
    # A lost AUDIO message is counted by its packets.
    lost = Receiver(lambda h, i: loaded, wall_ms=lambda: NOW_MS)
    audio_messages = [m for m in messages if m[0][1] == audio.AUDIO_KIND_BYTE]
    for m in messages:
        if m is not audio_messages[3]:
            lost.handle(m, 0.0)
    n = len(wire.parse_message(audio_messages[3], NOW_MS).audio.packets)
    assert lost.audio_stats["audio_lost"] == n


def test_a_receiver_that_predates_audio_drops_it_and_still_plays_the_face(loaded, stream, monkeypatch):
    """Before AUDIO, kind byte 0x01 was a reserved kind 00: dropped as `envelope kind`."""
    header, packets = stream
    messages = [wire.header_message(3, header.to_bytes(), {}, 0),
                audio.audio_message(0, 0, 648, [b"\xfc\x01"] * 4)] + \
        [wire.packet_message(k, 0, [p]) for k, p in enumerate(packets)]
    monkeypatch.setattr(wire, "AUDIO_KIND_BYTE", -1)        # the parser of a receiver before AUDIO
    old = Receiver(lambda h, i: loaded)
    frames = [f for m in messages for f in old.handle(m, 0.0)]
    assert old.stats["malformed"] == 1 and "envelope kind" in old.last_error
    assert sorted(f.frame.pts for f in frames) == list(range(N_FRAMES))


@dataclass(frozen=True)
class _FakePacket:
    data: bytes
    intra: bool

    def __bytes__(self):
        return self.data


def _messages_digest(batcher_module) -> tuple[int, str]:
    rng = np.random.default_rng(16)
    items = [(k / 25.0, _FakePacket(bytes(rng.integers(0, 256, int(rng.integers(1, 60)), dtype=np.uint8)),
                                    k % 12 == 0), 0 if k < 150 else 150) for k in range(200)]
    b = batcher_module.Batcher(session=0x1234ABCD, max_delay_ms=120)
    h, n = hashlib.sha256(), 0
    for _, m in batcher_module.timed_messages(b, bytes(range(60)), {"model_port": 5, "kbps": 2.0, "source": "x"},
                                              items, end=True):
        for f in m:
            h.update(len(f).to_bytes(4, "little") + f)
        n += 1
    return n, h.hexdigest()


def test_a_stream_without_sound_is_byte_for_byte_as_before():
    """The messages of a sound-less stream, against the digest the batcher before AUDIO
    (git f82a1a3, net/batch.py) gave for the same packets."""
    from facecast.net import batch
    assert _messages_digest(batch) == (53, "2d1987c32dc78eddeba9f38fb0427c5b84a9c791d370bedffd89b8e00b8dd75e")
    assert timed_messages is batch.timed_messages


# ---------------------------------------------------------------- the publisher, on a virtual clock


class _Clock:
    """Stands in for the ``time`` module in net/publisher.py: ``monotonic`` is virtual and
    moves only when the publisher waits (``serve_models``), so its schedule is exact."""

    def __init__(self):
        self.now = 1000.0

    def monotonic(self):
        return self.now

    def __getattr__(self, name):
        return getattr(time, name)


def _publish(model_file, source, loop: bool, until_pts: int | None = None):
    """Run the real Publisher over ``source`` on a virtual clock, its sockets bypassed:
    [(send time, message)] until END or a video packet of pts ``until_pts``."""
    import threading

    import facecast.net.publisher as publisher_module

    clock, sent, stop = _Clock(), [], threading.Event()
    pub = Publisher(model_file, "tcp://127.0.0.1:*", max_delay_ms=120)

    def wait(timeout_s):
        clock.now += max(timeout_s, 1e-6)

    def send(messages):
        for m in messages:
            sent.append((clock.now, m))
            if until_pts is not None and m[0][1] >> 6 == wire.PACKET and \
                    int.from_bytes(m[0][2:4], "little") >= until_pts:
                stop.set()

    pub.serve_models, pub._send = wait, send
    try:
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(publisher_module, "time", clock)
            pub.run(source, loop=loop, stop=stop)
    finally:
        pub.close()
    t0 = sent[0][0]
    return [(t - t0, m) for t, m in sent]


@pytest.fixture(scope="module")
def served(model_file, loaded, stream):
    """A clip with a click at 1.2 s (video pts 30) served looped, two passes and a bit:
    [(send time in s from the first message, message)]."""
    header, packets = stream
    source = source_of(header, packets)
    source.audio = audio.AudioFeed(clicks(3.0, [1.2]), 3 * audio.SAMPLE_RATE, loop=True, kbps=16)
    return _publish(model_file, source, loop=True, until_pts=160)


@pytest.fixture(scope="module")
def served_once(model_file, loaded, stream):
    """The same clip served once, to its END."""
    header, packets = stream
    source = source_of(header, packets)
    source.audio = audio.AudioFeed(clicks(3.0, [1.2]), 3 * audio.SAMPLE_RATE, kbps=16)
    sent = _publish(model_file, source, loop=False)
    assert sent[-1][1][0][:2] == b"\xf2\xc0"          # the END came
    return sent


def _ready(m) -> tuple[str, float] | None:
    """("audio" | "video", when the message's newest packet was ready, s from video pts 0)."""
    p = wire.parse_message(m)
    if p.audio is not None:
        return "audio", (p.audio.pts + p.audio.frame_samples * len(p.audio.packets)) / audio.SAMPLE_RATE
    if p.envelope.kind == wire.PACKET:               # one frame a packet: pts = counter
        return "video", (p.envelope.counter + p.envelope.count - 1) / RATE
    return None


def test_publisher_sends_the_sound_on_the_video_s_clock(served):
    """Every message goes at its newest packet's ready time or up to max_delay_ms later, the
    sound's and the pictures' alike, on one clock; the audio pts count on across the loop."""
    late = {"audio": [], "video": []}
    audio_pts = []
    for t, m in served:
        r = _ready(m)
        if r is None:
            continue
        late[r[0]].append(t - r[1])
        p = wire.parse_message(m)
        if p.audio is not None:
            audio_pts += [p.audio.pts + 960 * i for i in range(len(p.audio.packets))]
    for kind, values in late.items():
        assert min(values) >= -1e-6 and max(values) <= 0.120 + 1e-6, (kind, min(values), max(values))
    assert audio_pts[0] == 648 and audio_pts == list(range(648, audio_pts[-1] + 1, 960))
    assert audio_pts[-1] > 6 * audio.SAMPLE_RATE                  # two passes, the count going on
    # A real socket too: the AUDIO messages reach a subscriber as they left.
    assert all(len(m) == 1 for _, m in served)


def test_publisher_sends_the_sound_to_a_real_subscriber(model_file, stream):
    header, packets = stream
    source = source_of(header, packets)
    source.audio = audio.AudioFeed(clicks(3.0, [1.2]), 3 * audio.SAMPLE_RATE, kbps=16)
    pub = Publisher(model_file, "tcp://127.0.0.1:*", max_delay_ms=120)
    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    for topic in wire.TOPICS:
        sub.setsockopt(zmq.SUBSCRIBE, topic)
    sub.connect(pub.endpoint)
    got = []
    try:
        with running(pub, source, speed=4.0, warmup_s=0.3):
            end = time.monotonic() + 30
            while time.monotonic() < end:
                if sub.poll(100):
                    m = sub.recv_multipart()
                    got.append(wire.parse_message(m))
                    if m[0][:2] == b"\xf2\xc0":
                        break
    finally:
        sub.close(0)
    packets_heard = sum(len(p.audio.packets) for p in got if p.audio is not None)
    assert packets_heard == 150 and got[-1].envelope.kind == wire.END      # to the last sample (the flush)
    header_info = next(p.info for p in got if p.envelope.kind == wire.HEADER)
    assert header_info["audio_codec"] == "opus" and header_info["audio_kbps"] == 16.0


def _simulate_player(loaded, messages):
    """Play ``messages`` (arrival in stream seconds) on a virtual display clock in 1 ms
    steps: (player, frames shown [(index, stream time, t)], sound presented [(chunk, t)])."""
    player = Player("tcp://127.0.0.1:9", skip_late=None, log=lambda text: None)
    player.receiver.model_for = lambda h, i: loaded
    player._render = lambda frame: np.zeros((8, 8, 3), np.uint8)     # the pictures are not the point
    player._clock = lambda: clock[0]

    class Sink:
        def __init__(self):
            self.frames, self.sound = [], []

        def write(self, frame):
            self.frames.append((frame.index, frame.stream_time, clock[0]))

        def write_audio(self, chunk):
            self.sound.append((chunk, clock[0]))

    sink = Sink()
    player.sinks = [sink]
    clock = [0.0]
    timed = [(t + 0.005, m) for t, m in messages]     # 5 ms on the way
    end = timed[-1][0] + 1.0
    i = 0
    while clock[0] < end and not player._played_out():
        while i < len(timed) and timed[i][0] <= clock[0]:
            player.feed(timed[i][1], clock[0], 0.0)
            i += 1
        while (due := player.timeline.due_time()) is not None and due <= clock[0]:
            player.emit(0.0, clock[0])
        player._present_audio(clock[0])
        clock[0] += 0.001
    return player, sink


def test_av_sync_of_a_click_at_a_video_frame_is_within_40_ms(loaded, served):
    """The click starts at source 1.2 s, video pts 30 (and again at 3 s + 1.2 s after the
    loop): it is presented within 40 ms of the frame showing pts 30 (105); and the
    player's own sync measure agrees. The publisher runs on a virtual clock, its messages
    take 5 ms to come, the display is driven in 1 ms steps: a property of the timestamps."""
    player, sink = _simulate_player(loaded, served)
    assert sink.frames and sink.sound
    # Where the clicks are heard: each chunk's samples at its presentation time.
    heard = []
    for chunk, t in sink.sound:
        loud = np.flatnonzero(np.abs(chunk.pcm.astype(np.int32)) > 3000)
        at = chunk.due + loud[0] / audio.SAMPLE_RATE if len(loud) else None
        # handed over before it is heard (a chunk led by silence for a gap may start earlier)
        assert chunk.due + len(chunk.pcm) / audio.SAMPLE_RATE >= t - 1e-9
        if at is not None and (not heard or at - heard[-1] > 0.5):
            heard.append(at)
    shown = {round(s): t for _, s, t in sink.frames if np.isfinite(s)}
    assert 30 in shown and 105 in shown
    for pts, t_click in zip((30, 105), heard[:2]):
        assert abs(t_click - shown[pts]) <= 0.040, (pts, t_click, shown[pts])
    summary = player.summary()
    assert summary["audio"] == "opus" and summary["audio_lost"] == 0
    assert summary["audio_late"] == 0 and summary["audio_unmatched"] == 0
    assert summary["av_sync_ms_p99"] is not None and summary["av_sync_ms_p99"] <= 40
    assert summary["sync_error_ms_p99"] == summary["av_sync_ms_p99"]


def test_the_mp4_has_a_sound_track_as_long_as_its_pictures(loaded, served_once, tmp_path):
    """`play -o out.mp4`'s writer: AAC beside H.264, durations within a frame, the click
    at the frame that shows its instant."""
    from facecast.player.mp4 import write_av_mp4

    _player, sink = _simulate_player(loaded, served_once)
    events = sorted([(t, 0, ("video", np.full((32, 32, 3), 128, np.uint8), s)) for _, s, t in sink.frames] +
                    [(t, 1, ("audio", chunk)) for chunk, t in sink.sound], key=lambda e: (e[0], e[1]))
    path = tmp_path / "av.mp4"
    frames, samples = write_av_mp4(path, [e[2] for e in events], fps=25.0)
    assert frames == len(sink.frames)
    with av.open(str(path)) as c:
        v, a = c.streams.video[0], c.streams.audio[0]
        assert v.codec_context.name == "h264"
        assert a.codec_context.name == "aac" and a.sample_rate == 48000
        video_s = frames / 25.0
        audio_s = float(a.duration * a.time_base)
        assert abs(audio_s - video_s) <= 1 / 25 + 1024 / 48000, (audio_s, video_s)
        assert abs(samples / 48000 - audio_s) <= 2 * 1024 / 48000
        pcm = np.concatenate([f.to_ndarray()[0] for f in c.decode(a)])
    first_stream_time = sink.frames[0][1]
    click_mp4_s = onsets((pcm * 32767).astype(np.int16), 3000)[0] / 48000
    frame_of_click = (30 - first_stream_time) / 25.0
    assert abs(click_mp4_s - frame_of_click) <= 0.040 + 1024 / 48000


def test_silence_fills_a_lost_audio_packet():
    """A gap in the pts is silence of its length (and counted), not a shift of what follows."""
    feed = audio.AudioFeed(clicks(1.0, [0.5]), audio.SAMPLE_RATE, kbps=16)
    packets = list(feed.take(1.0))
    playout = audio.AudioPlayout()
    for k, (pts, data) in enumerate(packets):
        if k != 10:
            playout.add(1, pts, data)
    out = []
    while playout.head() is not None:
        out.append(playout.present())
    starts = [s for _, s, _ in out]
    assert starts[10] == packets[9][0] + 960 and len(out[10][2]) == 2 * 960
    assert playout.stats["audio_concealed_ms"] == 20.0
    pcm = np.concatenate([p for _, _, p in out])
    assert abs(onsets(pcm)[0] + starts[0] - round(0.5 * audio.SAMPLE_RATE)) < 480


# ---------------------------------------------------------------- the live view


def _get(url: str) -> bytes:
    import urllib.request
    with urllib.request.urlopen(url, timeout=5) as r:
        return r.read()


def _chunks(body: bytes):
    import struct
    last, n = struct.unpack_from("<II", body, 0)
    out, off = [], 8
    for _ in range(n):
        until, count = struct.unpack_from("<fI", body, off)
        off += 8
        out.append((until, np.frombuffer(body[off:off + 2 * count], np.int16)))
        off += 2 * count
    assert off == len(body)
    return last, out


def test_live_view_serves_the_newest_sound_after_a_sequence_number():
    from facecast.player.liveview import MAX_AUDIO_CHUNKS, LiveView

    view = LiveView(0)
    try:
        assert _chunks(_get(view.url + "audio.pcm")) == (0, [])
        now = time.monotonic()
        for k in range(MAX_AUDIO_CHUNKS + 20):
            view.audio(np.full(960, k, np.int16), now + 0.1 + k * 0.02)
        last, chunks = _chunks(_get(view.url + "audio.pcm?after=0"))
        assert last == MAX_AUDIO_CHUNKS + 20 and len(chunks) == MAX_AUDIO_CHUNKS   # bounded: the newest
        assert [int(c[1][0]) for c in chunks] == list(range(20, MAX_AUDIO_CHUNKS + 20))
        last2, newer = _chunks(_get(view.url + f"audio.pcm?after={last - 3}"))
        assert last2 == last and [int(c[1][0]) for c in newer] == [k - 1 for k in range(last - 2, last + 1)]
        assert 0 < newer[0][0] < 0.1 + (MAX_AUDIO_CHUNKS + 20) * 0.02           # seconds until due
        assert _chunks(_get(view.url + "audio.pcm?after=x"))[0] == last          # a bad query: from the start
    finally:
        view.close()


def test_live_view_page_plays_the_sound_back_to_back_in_chromium():
    """The page's WebAudio schedules each chunk at its due time, one after the other."""
    from pathlib import Path
    chromium = Path("/usr/bin/chromium")
    if not chromium.exists():
        pytest.skip(f"{chromium} is missing (Debian's chromium, installed by .ci/run)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    import threading

    from facecast.player.liveview import LiveView

    view = LiveView(0)
    stop = threading.Event()

    def speak():                    # 20 ms chunks handed over 100 ms ahead, as the player does
        start = time.monotonic()
        k = 0
        while not stop.is_set():
            due = start + 0.1 + k * 0.02
            view.audio(clicks(0.02, [0.0], 480), due)
            k += 1
            stop.wait(max(0.0, due - 0.1 - time.monotonic()))

    thread = threading.Thread(target=speak, daemon=True)
    thread.start()
    try:
        with sync_api.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(chromium), args=[
                "--no-sandbox", "--disable-gpu", "--no-first-run", "--autoplay-policy=no-user-gesture-required"])
            try:
                page = browser.new_page()
                page.add_init_script("""
                    window.__starts = [];
                    const start = AudioBufferSourceNode.prototype.start;
                    AudioBufferSourceNode.prototype.start = function (when) {
                      window.__starts.push([when, this.buffer.duration, this.context.currentTime]);
                      return start.call(this, when);
                    };""")
                page.goto(view.url, wait_until="domcontentloaded")     # the MJPEG never ends loading
                page.click("#sound")
                page.wait_for_function("() => window.__starts.length >= 25", timeout=20000)
                starts = page.evaluate("window.__starts")
            finally:
                browser.close()
    finally:
        stop.set()
        thread.join(5)
        view.close()
    when = np.array([s[0] for s in starts])
    assert all(abs(s[1] - 0.02) < 1e-6 for s in starts)
    assert all(s[0] >= s[2] - 1e-6 for s in starts)                 # never in the past
    steps = np.diff(when)[5:]                                        # once it has settled
    assert np.median(np.abs(steps - 0.02)) < 0.002, steps


def test_a_relay_forwards_audio_byte_for_byte_and_keeps_its_announcement(stream, tmp_path):
    from facecast.net.relay import Relay

    header, _packets = stream
    relay = Relay("tcp://127.0.0.1:9", "tcp://127.0.0.1:*", tmp_path / "cache")
    sent = []

    class Recorder:                      # the relay's downstream socket, recorded
        def send_multipart(self, frames):
            sent.append([bytes(f) for f in frames])

        def setsockopt(self, *args):
            pass

        def close(self, *args):
            pass

    real_pub, relay.pub = relay.pub, Recorder()
    try:
        hdr = wire.header_message(4, header.to_bytes(), {"model_port": 7, **audio.audio_info(16.0)}, 0)
        msg = audio.audio_message(0, 1234, 648, [b"\xfc\x01\x02"] * 3)
        relay.forward(hdr)
        relay.forward(msg)
        relay.forward([b"\xf2\x01\x00"])            # malformed: dropped
    finally:
        relay.pub = real_pub
        relay.close()
    assert sent[1] == msg and len(sent) == 2 and relay.stats["malformed"] == 1
    info = wire.parse_message(sent[0]).info
    assert info["audio_codec"] == "opus" and info["audio_kbps"] == 16.0 and info["model_port"] != 7


def test_serve_s_sound_options_say_what_is_wrong(model_file, stream, tmp_path, capsys):
    """A bad --audio-kbps is a usage error naming it; --audio-from a file without sound,
    one line naming the file (no traceback)."""
    from cli_helpers import run_cli
    from facecast.codec.bitstream import write_stream

    code, _, err = run_cli(["serve", model_file, tmp_path, "--bind", "tcp://127.0.0.1:*",
                            "--audio-kbps", "3"], capsys)
    assert code == 2 and "--audio-kbps" in err and "6, 128" in err
    text = tmp_path / "notes.txt"
    text.write_text("no sound here")
    header, packets = stream
    stream_path = tmp_path / "s.fcs"
    write_stream(stream_path, header, [bytes(p) for p in packets])
    code, _, err = run_cli(["serve", model_file, stream_path, "--bind", "tcp://127.0.0.1:*",
                            "--audio-from", text], capsys)
    assert code != 0 and str(text) in err and "Traceback" not in err, err
