"""Wire version 2's aggregation (net/batch.py) and its HEADER policy, end to end on loopback.

The Batcher alone on a virtual clock: no packet waits longer than ``max_delay_ms``,
every limit of a message holds, HEADERs go when they must, the welcome is always the
whole HEADER. Then a version-2 publisher of this file's own (the loop that
net/publisher.py runs: ``timed_messages`` paced in real time on an XPUB socket whose
welcome message is the batcher's) into the real player and relay on 127.0.0.1.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import zmq
from cli_helpers import time_limit
from facecast.net import wire
from facecast.net.batch import RECEIVER_INFO_KEYS, Batcher, timed_messages
from facecast.net.loopback import encode, moving_params, reference_decode
from facecast.net.relay import Relay
from facecast.player.offline import simulate
from facecast.player.playback import Player
from facecast.plugins.interpolation import interpolators
from hypothesis import given, settings
from hypothesis import strategies as st

N_FRAMES = 50


@pytest.fixture(autouse=True)
def deadline():
    with time_limit(40):
        yield


@pytest.fixture(scope="module")
def stream(loaded):
    """A 2 kbit/s stream, one frame a packet, an intra packet every 0.2 s (5 frames)."""
    pose, c = moving_params(loaded, N_FRAMES, seed=2)
    header, packets = encode(loaded, pose, c, kbps=2.0, intra_seconds=0.2)
    return header, packets, reference_decode(header, packets, loaded)


def _timed(header, packets, max_delay_ms, **kwargs):
    """(send time, message, the packets it holds with their ready times) at 25 fps."""
    batcher = Batcher(1, max_delay_ms, **kwargs)
    items = [(k * 0.04, p, 0) for k, p in enumerate(packets)]
    out = []
    ready = {bytes(p): t for t, p, _ in items}       # the packets of a test stream are distinct enough
    for t, m in timed_messages(batcher, header.to_bytes(), {"model_port": 1}, items):
        msg = wire.parse_message(m, now_ms=round(t * 1000))
        out.append((t, msg, [ready.get(bytes(p)) for p in msg.packets]))
    return out, batcher


# ---------------------------------------------------------------- the batcher alone


@settings(max_examples=60, deadline=None)
@given(max_delay_ms=st.integers(0, 1000), gaps=st.lists(st.integers(1, 300), min_size=1, max_size=60),
       sizes=st.lists(st.integers(1, 700), min_size=60, max_size=60), max_bytes=st.integers(1, 3000))
def test_no_packet_waits_longer_than_max_delay_and_every_limit_holds(max_delay_ms, gaps, sizes, max_bytes):
    batcher = Batcher(9, max_delay_ms, max_bytes=max_bytes)
    times = np.cumsum([0] + gaps) / 1000.0
    sent, ready_at = [], {}
    for k, t in enumerate(times):
        data = bytes([k % 128]) + bytes(sizes[k % 60] - 1)
        ready_at[k] = t
        while batcher.deadline() < t:
            due = batcher.deadline()
            sent += [(due, m) for m in batcher.flush(due)]
        sent += [(t, m) for m in batcher.packet(data, k % 7 == 0, 0, t)]
    due = batcher.deadline()
    sent += [(due, m) for m in batcher.flush(due)]
    k = 0
    for t, m in sent:
        msg = wire.parse_message(m, now_ms=0)
        assert msg.envelope.counter == k % 65536
        assert 1 <= len(msg.packets) <= wire.MAX_PACKETS_PER_MESSAGE
        assert len(msg.packets) == 1 or sum(map(len, msg.packets)) <= max_bytes
        for j in range(len(msg.packets)):
            assert t - ready_at[k + j] <= max_delay_ms / 1000.0 + 1e-9
        if max_delay_ms == 0:
            assert len(msg.packets) == 1
        k += len(msg.packets)
    assert k == len(times) and batcher.stats["packets"] == k


def test_aggregation_cuts_the_wire_bytes(stream):
    header, packets, _ = stream
    counts = {}
    for delay in (0, 40, 120, 250):
        timed, batcher = _timed(header, packets, delay)
        counts[delay] = (len(timed), batcher.stats["wire_bytes"])
        for t, msg, ready in timed:                       # and holds nothing longer than the delay
            assert all(r is None or t - r <= delay / 1000 + 1e-9 for r in ready)
    assert counts[0][0] > counts[40][0] > counts[120][0] > counts[250][0]
    assert counts[0][1] > counts[40][1] > counts[120][1] > counts[250][1]
    # 120 ms at 25 fps: four packets a message (0, 40, 80, 120 ms)
    assert counts[120][0] <= len(packets) / 4 + 2


def test_a_message_never_spans_a_pts_offset_change_and_intra_messages_give_the_offset():
    batcher = Batcher(1, 500)
    out = batcher.packet(b"\x80a", True, 0, 0.0) + batcher.packet(b"\x01b", False, 0, 0.04)
    out += batcher.packet(b"\x80c", True, 100, 0.08)         # a new pass of a loop
    out += batcher.packet(b"\x01d", False, 100, 0.12) + batcher.flush(0.2)
    out += batcher.packet(b"\x02e", False, 100, 0.3) + batcher.flush(0.4)
    out += batcher.packet(b"\x80f", True, 100, 0.5) + batcher.flush(0.6)     # intra: a receiver may start here
    msgs = [wire.parse_message(m, now_ms=0) for m in out]
    assert [m.packets for m in msgs] == [(b"\x80a", b"\x01b"), (b"\x80c", b"\x01d"), (b"\x02e",), (b"\x80f",)]
    assert [m.envelope.pts_offset for m in msgs] == [0, 100, None, 100]


def test_headers_go_first_when_changed_and_every_interval_the_welcome_is_whole():
    batcher = Batcher(5, 120, header_interval_s=2.0)
    h1, h2 = bytes(range(60)), bytes(range(1, 61))
    info = {"model_port": 7, "kbps": 2.0, "source": "clip"}
    first = batcher.header(h1, info, 0.0)                        # the session's first: whole info
    assert len(first) == 1 and wire.parse_message(first[0]).info == {**info, "max_delay_ms": 120}
    batcher.packet(b"\x80x", True, 0, 0.0)
    assert batcher.header(h1, info, 1.0) == []                   # unchanged, within the interval
    again = batcher.header(h1, info, 2.5)                         # the interval: the keys receivers use
    msg = wire.parse_message(again[0])
    assert set(msg.info) == set(RECEIVER_INFO_KEYS) and msg.envelope.counter == batcher.counter == 0
    changed = batcher.header(h2, info, 2.6)                       # pending packets go first
    assert [wire.parse_message(m).envelope.kind for m in changed] == [wire.PACKET, wire.HEADER]
    assert wire.parse_message(changed[1]).envelope.counter == 1
    welcome = wire.parse_message([batcher.welcome])
    assert welcome.stream_header == h2 and welcome.envelope.counter is None
    assert welcome.info == {**info, "max_delay_ms": 120} and welcome.envelope.session == 5
    end = batcher.end(3.0)
    assert wire.parse_message(end[-1]).envelope.kind == wire.END


def test_a_packet_added_after_the_deadline_goes_at_once_with_the_late_batch():
    """A caller that does not wait on ``deadline()`` (a live source blocked on its next
    frame) still gets the batch as soon as it calls again."""
    batcher = Batcher(1, 100)
    assert batcher.packet(b"\x80a", True, 0, 0.0) == []
    sent = batcher.packet(b"\x01b", False, 0, 0.15)
    assert len(sent) == 1 and wire.parse_message(sent[0]).packets == (b"\x80a", b"\x01b")
    assert batcher.deadline() == float("inf")


def test_next_at_sends_a_live_source_s_batch_before_its_deadline_passes():
    batcher = Batcher(1, 100)
    assert batcher.packet(b"\x80a", True, 0, 0.0, next_at=0.04) == []
    assert batcher.packet(b"\x01b", False, 0, 0.04, next_at=0.08) == []
    sent = batcher.packet(b"\x02c", False, 0, 0.08, next_at=0.12)    # 0.12 > the 0.1 deadline
    assert len(sent) == 1 and len(wire.parse_message(sent[0]).packets) == 3


@pytest.mark.parametrize("bad", [{"max_delay_ms": -1}, {"max_delay_ms": 1001}, {"max_delay_ms": 1.5},
                                 {"max_bytes": 0}, {"max_bytes": 65536}, {"header_interval_s": 0}])
def test_batcher_refuses_settings_out_of_range(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        Batcher(1, **{"max_delay_ms": 120, **bad})


def test_the_player_s_buffer_grows_by_the_aggregation_delay(loaded, stream):
    """On the player's own loop (offline): aggregated streams conceal no more than one
    packet a message; without the longer buffer their oldest packets come too late."""
    header, packets, _ = stream
    linear = interpolators.get("linear")
    base = sum(s.concealed for s in simulate(header, packets, loaded, linear)[0])
    for delay in (120, 250):
        samples, stats = simulate(header, packets, loaded, linear, max_delay_ms=delay)
        assert sum(s.concealed for s in samples) == base and stats["lost_packets"] == 0
        assert stats["wire_bytes"] < simulate(header, packets, loaded, linear, version=1)[1]["wire_bytes"] / 2


# ---------------------------------------------------------------- end to end on loopback


class Cast:
    """A version-2 publisher on 127.0.0.1: the stream looped, through a Batcher, paced in
    real time on an XPUB socket whose welcome is the batcher's (net/publisher.py's loop)."""

    def __init__(self, header, packets, max_delay_ms=120, header_interval_s=1000.0, welcome=True):
        self.header, self.packets = header, packets
        self.batcher = Batcher(None, max_delay_ms, header_interval_s=header_interval_s)
        self.welcome = welcome
        self.pub = zmq.Context.instance().socket(zmq.XPUB)
        self.pub.setsockopt(zmq.LINGER, 0)
        self.pub.bind("tcp://127.0.0.1:*")
        self.endpoint = self.pub.getsockopt_string(zmq.LAST_ENDPOINT)
        self.sent: list[list[bytes]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _items(self):
        periods = self.packets[-1].pts + self.packets[-1].n_frames
        k = 0
        while True:
            yield k * 0.04, self.packets[k % len(self.packets)], (k // len(self.packets)) * periods
            k += 1

    def _run(self):
        start, start_ms, shown = time.monotonic(), time.time_ns() // 1_000_000, None
        messages = timed_messages(self.batcher, self.header.to_bytes(), {"model_port": 0}, self._items(),
                                  wall_ms_at=lambda t: start_ms + round(t * 1000))
        for t, m in messages:
            while not self._stop.is_set() and time.monotonic() < start + t:
                if self.pub.poll(5):
                    self.pub.recv(zmq.NOBLOCK)            # subscriptions: read and dropped
            if self._stop.is_set():
                return
            if self.welcome and self.batcher.welcome is not shown:
                shown = self.batcher.welcome
                self.pub.setsockopt(zmq.XPUB_WELCOME_MSG, shown)
            self.pub.send_multipart(m)
            self.sent.append(m)

    def close(self):
        self._stop.set()
        self._thread.join(5)
        self.pub.close(0)


def _player(endpoint, tmp_path, model_file, **kwargs) -> Player:
    kwargs.setdefault("render", False)
    kwargs.setdefault("skip_late", None)
    player = Player(endpoint, model_path=str(model_file), cache_dir=tmp_path / "cache",
                    log=lambda text: None, **kwargs)
    player.keep_frames = True
    return player


def test_an_aggregated_stream_plays_end_to_end_at_its_wire_rate(model_file, stream, tmp_path):
    header, packets, _ = stream
    cast = Cast(header, packets, max_delay_ms=120)
    try:
        result = _player(cast.endpoint, tmp_path, model_file).run(frames=60, timeout_s=20)
    finally:
        cast.close()
    assert result["frames"] == 60 and result["lost_packets"] == 0 and result["malformed"] == 0
    assert result["undecodable_packets"] + result["waiting_packets"] < 5     # until the first intra packet
    assert result["wire_kbps"] < 2 * result["received_kbps"]               # v1: about 6 times
    assert result["max_delay_ms"] == 120
    # Latency counts the aggregation: at least the 120 ms the jitter buffer grew by, on top of
    # its 3 frames, and not much more.
    assert 200 < result["latency_ms_p50"] < 400, result["latency_ms_p50"]
    sent_packets = [wire.parse_message(m).envelope.count for m in cast.sent
                    if wire.parse_message(m).envelope.kind == wire.PACKET]
    assert max(sent_packets) == 4                                          # 0, 40, 80, 120 ms


@pytest.mark.parametrize("welcome", [True, False])
def test_a_late_joiner_starts_within_an_intra_interval_from_the_welcome(model_file, stream, tmp_path, welcome):
    """No HEADER is broadcast after the first (the interval is 1000 s): a player joining
    later has only the welcome. Without it (``welcome=False``) the player never starts."""
    header, packets, expected = stream
    cast = Cast(header, packets, max_delay_ms=120, welcome=welcome)
    try:
        time.sleep(0.6)                                         # the first HEADER is long gone
        player = _player(cast.endpoint, tmp_path, model_file)
        result = player.run(frames=10, timeout_s=3 if welcome else 2)
    finally:
        cast.close()
    if not welcome:
        assert result["frames"] == 0 and result["decoded_frames"] == 0
        return
    assert result["frames"] == 10 and result["headers"] >= 1
    # From the first message (the welcome) to the first decoded frame: the wait for an intra
    # packet (0.2 s) and one message of aggregation (0.12 s), with room for a loaded machine.
    assert result["first_decoded_s"] - result["first_message_s"] < 0.2 + 0.12 + 0.25
    first_pts = round(player.samples[0][1])
    np.testing.assert_allclose(player.shown[0].vector, expected[first_pts % N_FRAMES], atol=1e-12)


def test_the_topic_prefixes_select_each_version(stream):
    header, packets, _ = stream
    ctx = zmq.Context.instance()
    cast = Cast(header, packets, max_delay_ms=40)
    subs = {}
    try:
        for name, topic in (("v2", wire.TOPIC2), ("v1", wire.TOPIC), ("other", b"\xf3")):
            s = ctx.socket(zmq.SUB)
            s.setsockopt(zmq.LINGER, 0)
            s.setsockopt(zmq.SUBSCRIBE, topic)
            s.connect(cast.endpoint)
            subs[name] = s
        time.sleep(0.8)
        got = {name: [] for name in subs}
        for name, s in subs.items():
            while s.poll(0):
                got[name].append(s.recv_multipart())
    finally:
        cast.close()
        for s in subs.values():
            s.close(0)
    assert len(got["v2"]) >= 10 and got["v1"] == [] and got["other"] == []
    kinds = [wire.parse_message(m).envelope.kind for m in got["v2"]]
    assert kinds[0] == wire.HEADER and wire.PACKET in kinds        # the welcome came first


def test_a_relay_forwards_version_2_as_sent_and_welcomes_its_joiners(model_file, stream, tmp_path):
    header, packets, _ = stream
    cast = Cast(header, packets, max_delay_ms=120)
    relay = Relay(cast.endpoint, "tcp://127.0.0.1:*", cache_dir=tmp_path / "relay-cache")
    stop = threading.Event()
    thread = threading.Thread(target=relay.run, args=(stop,), daemon=True)
    thread.start()
    behind = zmq.Context.instance().socket(zmq.SUB)
    try:
        behind.setsockopt(zmq.LINGER, 0)
        behind.setsockopt(zmq.SUBSCRIBE, wire.TOPIC2)
        behind.connect(relay.endpoint)
        time.sleep(0.8)                           # the relay's only HEADER came with its welcome
        player = _player(relay.endpoint, tmp_path, model_file)
        result = player.run(frames=10, timeout_s=4)
        got = []
        while behind.poll(0):
            got.append(behind.recv_multipart())
    finally:
        stop.set()
        thread.join(5)
        relay.close()
        cast.close()
        behind.close(0)
    assert result["frames"] == 10 and result["lost_packets"] == 0
    assert relay.stats["welcomes"] >= 1 and relay.stats["malformed"] == 0
    welcome = wire.parse_message([relay._welcome])
    assert welcome.info["model_port"] == relay.model_port and welcome.info["max_delay_ms"] == 120
    assert wire.parse_message(got[0]).envelope.kind == wire.HEADER          # the relay's welcome
    # Byte for byte: every PACKET message behind the relay is one the publisher sent.
    forwarded = [m[0] for m in got if wire.parse_message(m).envelope.kind == wire.PACKET]
    assert len(forwarded) >= 5, len(forwarded)
    assert set(forwarded) <= {m[0] for m in cast.sent}


def test_a_header_without_info_is_no_refusal_model_port_0_is(stream, tmp_path):
    """A version-2 HEADER may carry no info map: for a model the player lacks, that is "no
    model service named yet" (dropped, counted, tried again), not "none" (the stream refused)."""
    from facecast.net.receiver import ForeignModelError

    header, _, _ = stream
    player = Player("tcp://127.0.0.1:1", cache_dir=tmp_path / "empty-cache", render=False, log=lambda t: None)
    player.feed(wire.header_message(7, header.to_bytes(), None, 0), 0.0, 0.0)
    assert player.receiver.stats["model_errors"] == 1 and player.receiver.decoder is None
    with pytest.raises(ForeignModelError, match="no model service"):
        player.feed(wire.header_message(7, header.to_bytes(), {"model_port": 0}), 0.0, 0.0)


def test_without_aggregation_version_2_plays_as_version_1_did(loaded, stream):
    """benchmarks/bench_net_loss.py's numbers carry over: at max_delay_ms 0 the player's loop
    conceals exactly the same frames under the same losses in either version."""
    from facecast.net.receiver import LossModel

    header, packets, _ = stream
    cubic = interpolators.get("cubic")
    runs = {}
    for version in (1, 2):
        samples, stats = simulate(header, packets, loaded, cubic, loss=LossModel(0.2, burst=2, seed=4),
                                  version=version)
        runs[version] = ([(s.index, s.concealed) for s in samples], [s.frame.vector for s in samples],
                         stats["lost_packets"])
    assert runs[1][0] == runs[2][0] and runs[1][2] == runs[2][2] > 0
    np.testing.assert_array_equal(np.array(runs[1][1]), np.array(runs[2][1]))
