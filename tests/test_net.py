"""The broadcast on loopback: late join, loss concealment, model delivery, refusal, malformed input.

Publisher, relay and player run in threads of this process on 127.0.0.1 with
ephemeral ports; the clocks run 4x faster than real time to keep the tests short.
Every test has a deadline (SIGALRM) so a hang fails instead of stalling CI.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from cli_helpers import time_limit
import zmq

from facecast.model.modelio import save_model
from facecast.net import wire
from facecast.net.loopback import encode, moving_params, reference_decode, running, source_of
from facecast.net.models import ModelCache, ModelFetchError, fetch_model
from facecast.net.publisher import Publisher
from facecast.net.receiver import ForeignModelError
from facecast.net.relay import Relay
from facecast.net.sockets import load_curve
from facecast.player.playback import Player

SPEED = 4.0
N_FRAMES = 50           # 2 s of stream, 0.5 s of wall time at SPEED


@pytest.fixture(autouse=True)
def deadline():
    with time_limit(30):
        yield


@pytest.fixture(scope="module")
def stream(loaded):
    """A 50-frame stream, every packet one frame, an intra packet every 5 frames (0.2 s)."""
    pose, c = moving_params(loaded, N_FRAMES, seed=1)
    header, packets = encode(loaded, pose, c, kbps=4.0, intra_seconds=0.2)
    return header, packets, reference_decode(header, packets, loaded)


def _play(endpoint, cache, **kwargs) -> Player:
    kwargs.setdefault("speed", SPEED)
    kwargs.setdefault("render", False)
    kwargs.setdefault("skip_late", None)          # a loaded CI machine must not skip frames here
    kwargs.setdefault("jitter_frames", 12)        # 120 ms of real time at 4x: room for a loaded machine
    player = Player(endpoint, cache_dir=cache, log=lambda text: None, **kwargs)
    player.keep_frames = True
    return player


def test_late_join_starts_at_the_next_intra_packet_with_the_right_frame(model_file, loaded, stream, tmp_path):
    header, packets, expected = stream
    intra_interval = 5
    pub = Publisher(model_file, "tcp://127.0.0.1:*")
    with running(pub, source_of(header, packets), loop=True, speed=SPEED):
        time.sleep(0.35)                          # the stream is well under way
        player = _play(pub.endpoint, tmp_path / "cache")
        result = player.run(frames=20, timeout_s=15)
    assert result["frames"] == 20
    # Packets that arrived before the first decodable one: fewer than one intra interval
    # (the header rides with every intra packet).
    assert result["waiting_packets"] < intra_interval
    assert result["lost_packets"] == 0 and result["concealed_frames"] == 0
    # The first frame shown is exactly the stream's frame at that pts (the loop adds 50 per pass).
    first_pts = round(player.samples[0][1])
    assert first_pts > 0
    np.testing.assert_allclose(player.shown[0].vector, expected[first_pts % N_FRAMES], atol=1e-12)
    assert packets[first_pts % N_FRAMES].intra


class DropCounters:
    """Drop the PACKET messages whose counters are listed (a deterministic loss)."""

    def __init__(self, counters):
        self.counters = set(counters)
        self.dropped = 0

    def drop(self, envelope) -> bool:
        if envelope.counter in self.counters:
            self.dropped += 1
            return True
        return False


def test_a_lost_packet_is_concealed_from_its_neighbours(model_file, loaded, tmp_path):
    # Every packet intra: losing packet 22 costs exactly frame 22.
    pose, c = moving_params(loaded, N_FRAMES, seed=2)
    header, packets = encode(loaded, pose, c, kbps=8.0, intra_seconds=0.04)
    expected = reference_decode(header, packets, loaded)
    assert all(p.intra for p in packets)
    pub = Publisher(model_file, "tcp://127.0.0.1:*")
    player = _play(pub.endpoint, tmp_path / "cache", loss=DropCounters({22}), interp="linear")
    with running(pub, source_of(header, packets), speed=SPEED, warmup_s=0.3):
        result = player.run(frames=40, timeout_s=15)
    assert result["lost_packets"] == 1
    shown = {round(s): (v, concealed) for (k, s, concealed), v in zip(player.samples, (f.vector for f in player.shown))}
    assert 22 in shown and shown[22][1], "frame 22 must be shown, marked concealed"
    np.testing.assert_allclose(shown[22][0], (expected[21] + expected[23]) / 2, atol=1e-9)
    assert result["concealed_frames"] == 1
    for pts in (21, 23):
        assert not shown[pts][1]
        np.testing.assert_allclose(shown[pts][0], expected[pts], atol=1e-12)


def test_model_is_fetched_hash_checked_and_cached(model_file, loaded, stream, tmp_path):
    header, packets, expected = stream
    cache = tmp_path / "cache"
    pub = Publisher(model_file, "tcp://127.0.0.1:*")
    with running(pub, source_of(header, packets), loop=True, speed=SPEED):
        result = _play(pub.endpoint, cache).run(frames=5, timeout_s=15)
    assert result["model_fetched"] and result["frames"] == 5
    cached = ModelCache(cache).path(loaded.model_id)
    assert cached.read_bytes() == model_file.read_bytes()
    # A second player finds it in the cache and fetches nothing.
    pub = Publisher(model_file, "tcp://127.0.0.1:*")
    with running(pub, source_of(header, packets), loop=True, speed=SPEED):
        again = _play(pub.endpoint, cache).run(frames=5, timeout_s=15)
    assert not again["model_fetched"] and again["frames"] == 5


def test_a_corrupted_model_is_rejected_and_never_cached(model_file, loaded, tmp_path):
    """A model service answering with one flipped byte: the hash check refuses the file."""
    data = bytearray(model_file.read_bytes())
    data[len(data) // 2] ^= 0x01
    ctx = zmq.Context.instance()
    router = ctx.socket(zmq.ROUTER)
    router.setsockopt(zmq.LINGER, 0)
    router.bind("tcp://127.0.0.1:*")
    endpoint = router.getsockopt_string(zmq.LAST_ENDPOINT)
    stop = threading.Event()

    def serve():
        from facecast.net.models import answer_request
        while not stop.is_set():
            if router.poll(50):
                frames = router.recv_multipart()
                router.send_multipart(frames[:2] + answer_request(frames[2:], lambda mid: bytes(data)))

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    cache = ModelCache(tmp_path / "cache")
    try:
        with pytest.raises(ModelFetchError, match="hash"):
            fetch_model(ctx, endpoint, loaded.model_id, cache, timeout_s=2)
    finally:
        stop.set()
        thread.join(2)
        router.close(0)
    assert not cache.has(loaded.model_id)
    assert not cache.folder.exists() or not any(cache.folder.glob("*.fcm*"))   # no file, no partial


def test_a_stream_for_another_model_is_refused(model_file, build, stream, tmp_path):
    header, packets, _ = stream
    other = tmp_path / "other.fcm"
    other_id = save_model(build(0.9, 0.9), other)
    pub = Publisher(model_file, "tcp://127.0.0.1:*")
    with running(pub, source_of(header, packets), loop=True, speed=SPEED):
        player = _play(pub.endpoint, tmp_path / "cache", model_path=str(other))
        with pytest.raises(ForeignModelError) as err:
            player.run(frames=5, timeout_s=10)
    text = str(err.value)
    assert header.model_id in text and other_id in text and "refusing" in text


def test_malformed_messages_are_counted_and_dropped(model_file, loaded, stream, tmp_path):
    """Junk between real messages on the same PUB socket: every junk message counted, play goes on."""
    header, packets, expected = stream
    ctx = zmq.Context.instance()
    pub = ctx.socket(zmq.PUB)
    pub.setsockopt(zmq.LINGER, 0)
    pub.bind("tcp://127.0.0.1:*")
    endpoint = pub.getsockopt_string(zmq.LAST_ENDPOINT)
    player = _play(endpoint, tmp_path / "cache", model_path=str(model_file))
    junk = [
        [b"FCNW"],                                                   # a short envelope
        [b"FCNW" + bytes(28), b"x"],                                 # version 0
        [wire.Envelope(wire.PACKET, 7, 0, 0).to_bytes()],            # PACKET without its packet
        [wire.Envelope(wire.PACKET, 7, 0, 0).to_bytes(), b""],       # an empty packet
        [wire.Envelope(wire.PACKET, 7, 0, 0).to_bytes(), bytes(70000)],   # an oversized one
        [wire.Envelope(wire.HEADER, 7, 0, 0).to_bytes(), b"FCST" + bytes(60), b"\x80"],  # bad header
        [wire.Envelope(wire.HEADER, 7, 0, 0).to_bytes(), header.to_bytes(), b"\xc1"],    # bad msgpack
        [b"FCNW\x01\x09" + bytes(26)],                               # unknown kind
        [b"FCNW" + bytes(28)] * 4,                                   # too many frames
    ]
    result = {}
    thread = threading.Thread(target=lambda: result.update(player.run(timeout_s=15)))
    thread.start()
    # Wait until the subscription is through (PUB drops everything before it).
    while player.receiver.stats["messages"] == 0 and thread.is_alive():
        pub.send_multipart([b"FCNW"])
        time.sleep(0.02)
    time.sleep(0.05)
    warmup_junk = player.receiver.stats["malformed"]
    session, counter, t0 = 7, 0, time.monotonic()
    for k, packet in enumerate(packets):
        time.sleep(max(0.0, t0 + k * 0.04 / SPEED - time.monotonic()))     # paced as a publisher
        if packet.intra:
            pub.send_multipart(wire.build_header_message(
                wire.Envelope(wire.HEADER, session, counter, time.time_ns() // 1000),
                header.to_bytes(), {"model_port": 0}))
        pub.send_multipart(junk[k % len(junk)])
        pub.send_multipart(wire.build_packet_message(
            wire.Envelope(wire.PACKET, session, counter, time.time_ns() // 1000), bytes(packet)))
        counter += 1
    pub.send_multipart(wire.build_end_message(wire.Envelope(wire.END, session, counter, 0)))
    thread.join(15)
    pub.close(0)
    # Every junk message was counted as malformed and dropped; every real frame decoded and shown.
    assert player.receiver.stats["malformed"] - warmup_junk == len(packets)
    assert result["decoded_frames"] == N_FRAMES
    assert result["lost_packets"] == 0 and result["undecodable_packets"] == 0
    # (Every frame decoded in time is shown as decoded; on a loaded machine one may arrive after
    # its display time and be concealed instead, which is not what this test is about.)
    assert result["frames"] >= N_FRAMES - 1 and result["concealed_frames"] <= 2


def test_an_oversized_frame_is_cut_off_by_the_transport_and_play_goes_on(model_file, stream, tmp_path):
    """A 300 kB frame: libzmq's MAXMSGSIZE drops that connection unread; the player resubscribes."""
    header, packets, _ = stream
    ctx = zmq.Context.instance()
    pub = ctx.socket(zmq.PUB)
    pub.setsockopt(zmq.LINGER, 0)
    pub.bind("tcp://127.0.0.1:*")
    endpoint = pub.getsockopt_string(zmq.LAST_ENDPOINT)
    player = _play(endpoint, tmp_path / "cache", model_path=str(model_file), resubscribe_s=0.5)
    result = {}
    thread = threading.Thread(target=lambda: result.update(player.run(timeout_s=20)))
    thread.start()
    while player.receiver.stats["messages"] == 0 and thread.is_alive():
        pub.send_multipart([b"FCNW"])
        time.sleep(0.02)
    malformed_before = player.receiver.stats["malformed"]
    pub.send_multipart([wire.Envelope(wire.PACKET, 9, 0, 0).to_bytes(), bytes(300_000)])
    t0, n = time.monotonic(), 0
    while player.receiver.stats["decoded_frames"] < N_FRAMES and time.monotonic() - t0 < 12:
        packet = packets[n % len(packets)]
        loop = n // len(packets)
        time.sleep(max(0.0, t0 + n * 0.04 / SPEED - time.monotonic()))     # paced as a publisher
        if packet.intra:
            pub.send_multipart(wire.build_header_message(
                wire.Envelope(wire.HEADER, 9, n, time.time_ns() // 1000, loop * N_FRAMES),
                header.to_bytes(), {}))
        pub.send_multipart(wire.build_packet_message(
            wire.Envelope(wire.PACKET, 9, n, time.time_ns() // 1000, loop * N_FRAMES), bytes(packet)))
        n += 1
    pub.send_multipart(wire.build_end_message(wire.Envelope(wire.END, 9, n, 0)))
    thread.join(15)
    pub.close(0)
    assert "messages" in result, "the player must survive"
    assert result["resubscribed"] >= 1
    # The oversized message never reached the parser (it would have been counted malformed).
    assert player.receiver.stats["malformed"] == malformed_before
    assert result["decoded_frames"] >= N_FRAMES


def test_relay_forwards_and_serves_the_model_from_its_cache(model_file, loaded, stream, tmp_path):
    header, packets, expected = stream
    pub = Publisher(model_file, "tcp://127.0.0.1:*")
    relay = Relay(pub.endpoint, "tcp://127.0.0.1:*", cache_dir=tmp_path / "relay-cache")
    with running(pub, source_of(header, packets), loop=True, speed=SPEED), running(relay):
        player = _play(relay.endpoint, tmp_path / "cache")
        result = player.run(frames=20, timeout_s=20)
    assert result["frames"] == 20 and result["model_fetched"]
    assert relay.stats["models_fetched"] == 1 and relay.stats["model_requests"] >= 1
    assert pub.stats["model_requests"] >= 1            # the relay's fetch, not the player's
    assert ModelCache(tmp_path / "relay-cache").has(loaded.model_id)
    first = round(player.samples[0][1])
    np.testing.assert_allclose(player.shown[0].vector, expected[first % N_FRAMES], atol=1e-12)


def test_player_resumes_after_a_publisher_restart(model_file, loaded, stream, tmp_path):
    header, packets, expected = stream
    pub = Publisher(model_file, "tcp://127.0.0.1:*")
    endpoint = pub.endpoint
    player = _play(endpoint, tmp_path / "cache", model_path=str(model_file))
    result = {}
    thread = threading.Thread(target=lambda: result.update(player.run(frames=120, timeout_s=20)))
    with running(pub, source_of(header, packets), loop=True, speed=SPEED):
        thread.start()
        time.sleep(0.6)
    time.sleep(0.2)                                    # nobody sends: the player holds the face
    pub2 = Publisher(model_file, endpoint)
    with running(pub2, source_of(header, packets), loop=True, speed=SPEED):
        thread.join(20)
    assert result["frames"] == 120
    assert result["sessions"] == 2
    sessions_seen = player.timeline.session
    assert sessions_seen == pub2.session


def test_curve_receiver_accepts_only_the_broadcasters_key(model_file, stream, tmp_path):
    import zmq.auth
    header, packets, _ = stream
    keys = tmp_path / "keys"
    keys.mkdir()
    server_public, server_secret = zmq.auth.create_certificates(str(keys), "broadcaster")
    impostor_public, _ = zmq.auth.create_certificates(str(keys), "impostor")
    server = load_curve(secret_file=server_secret)
    pub = Publisher(model_file, "tcp://127.0.0.1:*", curve=server)
    with running(pub, source_of(header, packets), loop=True, speed=SPEED):
        good = _play(pub.endpoint, tmp_path / "cache", curve=load_curve(server_key_file=server_public))
        ok = good.run(frames=10, timeout_s=15)
        bad = _play(pub.endpoint, tmp_path / "cache2", curve=load_curve(server_key_file=impostor_public))
        refused = bad.run(frames=10, timeout_s=0.8)
        plain = _play(pub.endpoint, tmp_path / "cache3")
        unencrypted = plain.run(frames=10, timeout_s=0.5)
    assert ok["frames"] == 10 and ok["model_fetched"]          # the model service is CURVE too
    assert refused["frames"] == 0 and refused["messages"] == 0
    assert unencrypted["messages"] == 0


def test_curve_relay_forwards_only_from_the_publisher_it_knows(model_file, stream, tmp_path):
    import zmq.auth
    header, packets, _ = stream
    keys = tmp_path / "keys"
    keys.mkdir()
    pub_public, pub_secret = zmq.auth.create_certificates(str(keys), "publisher")
    relay_public, relay_secret = zmq.auth.create_certificates(str(keys), "relay")
    other_public, _ = zmq.auth.create_certificates(str(keys), "other")
    pub = Publisher(model_file, "tcp://127.0.0.1:*", curve=load_curve(secret_file=pub_secret))
    trusting = Relay(pub.endpoint, "tcp://127.0.0.1:*", cache_dir=tmp_path / "relay-cache",
                     upstream_curve=load_curve(server_key_file=pub_public),
                     downstream_curve=load_curve(secret_file=relay_secret))
    wary = Relay(pub.endpoint, "tcp://127.0.0.1:*", cache_dir=tmp_path / "wary-cache",
                 upstream_curve=load_curve(server_key_file=other_public))
    with running(pub, source_of(header, packets), loop=True, speed=SPEED), running(trusting), \
            running(wary):
        ok = _play(trusting.endpoint, tmp_path / "cache",
                   curve=load_curve(server_key_file=relay_public)).run(frames=10, timeout_s=15)
        nothing = _play(wary.endpoint, tmp_path / "cache2").run(frames=10, timeout_s=0.8)
    assert ok["frames"] == 10 and ok["model_fetched"] and trusting.stats["models_fetched"] == 1
    assert nothing["messages"] == 0 and wary.stats["forwarded"] == 0


def test_a_parameter_file_is_encoded_for_serving(loaded, tmp_path):
    """`facecast serve MODEL PARAMS.npz --kbps R`: the file is encoded here, and its
    packets decode to every frame (this path once failed to unpack its input)."""
    from fractions import Fraction

    from facecast.net.publisher import encoded_source
    from facecast.params import Sequence, write_params

    pose, c = moving_params(loaded, N_FRAMES, seed=3)
    path = tmp_path / "talk.npz"
    write_params(path, Sequence(pose, c, np.arange(N_FRAMES), rate=Fraction(25)))
    source = encoded_source(loaded, path, kbps=4.0)
    decoded = reference_decode(source.header, source.packets, loaded)
    assert len(decoded) == N_FRAMES and source.name == "talk"
    assert source.kbps < 4.0 * 1.3
