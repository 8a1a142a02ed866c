"""The sending side of wire version 2: packets aggregated into messages, headers when needed.

A ``Batcher`` is given every packet as it becomes ready and returns the messages to
send now; it holds a packet back at most ``max_delay_ms`` (0: one message per packet),
so a low-rate stream is not buried under per-message overhead (spec/wire.md,
"Aggregation"). It also decides when the stream header goes out: it owns no socket,
so the publisher, the tests and ``player/offline.py`` drive it alike::

    batcher = Batcher(max_delay_ms=120)
    pub.setsockopt(zmq.XPUB_WELCOME_MSG, ...)          # batcher.welcome, when it changes
    for packet, due in paced(source):
        wait until min(due, batcher.deadline()), sending batcher.flush(now) at the deadline
        if packet.intra:
            send(batcher.header(stream_header, info, now))
        send(batcher.packet(bytes(packet), packet.intra, pts_offset, now))
    send(batcher.end(now))

Headers: a HEADER is broadcast at the session's first intra packet, whenever the
stream header or the info map changes, and otherwise at most every
``header_interval_s``; a receiver that joins in between gets the HEADER at once as the
socket's welcome message (``welcome``: ZMQ_XPUB_WELCOME_MSG, sent by libzmq to each
new subscriber before anything else), so joining costs one intra interval, as before,
without a HEADER on the wire every intra interval.
"""

from __future__ import annotations

import math
import secrets
import time
from collections.abc import Callable, Iterable, Iterator

from facecast.net import wire

__all__ = ["DEFAULT_MAX_BYTES", "DEFAULT_MAX_DELAY_MS", "HEADER_INTERVAL_S", "RECEIVER_INFO_KEYS",
           "Batcher", "timed_messages"]

DEFAULT_MAX_DELAY_MS = 120     # a packet waits at most this long for others to share its message
DEFAULT_MAX_BYTES = 1200       # packet bytes a message carries before it goes (one TCP segment on Ethernet)
HEADER_INTERVAL_S = 10.0       # a HEADER is broadcast at least this often (joiners get the welcome)
# The info keys a receiver acts on: every broadcast HEADER carries them; the welcome and a
# HEADER whose info changed carry the whole map.
RECEIVER_INFO_KEYS = ("max_delay_ms", "model_port")


def _wall_ms() -> int:
    return time.time_ns() // 1_000_000


class Batcher:
    """Packets in, version-2 messages out (module docstring). ``now`` is the caller's
    monotonic clock in seconds; send times are stamped from ``wall_ms`` (ms since the
    Unix epoch) when a message is built. Every method returns the messages (each a list
    of frames) to send at once, in order."""

    def __init__(self, session: int | None = None, max_delay_ms: int = DEFAULT_MAX_DELAY_MS,
                 max_bytes: int = DEFAULT_MAX_BYTES, header_interval_s: float = HEADER_INTERVAL_S,
                 wall_ms: Callable[[], int] = _wall_ms):
        if not (isinstance(max_delay_ms, int) and 0 <= max_delay_ms <= wire.MAX_DELAY_MS):
            raise ValueError(f"max_delay_ms: {max_delay_ms!r}, must be an int in 0..{wire.MAX_DELAY_MS}")
        if not 1 <= max_bytes <= wire.MAX_BATCH_PAYLOAD:
            raise ValueError(f"max_bytes: {max_bytes}, must be 1..{wire.MAX_BATCH_PAYLOAD}")
        if not header_interval_s > 0:
            raise ValueError(f"header_interval_s: {header_interval_s}, must be positive")
        self.session = secrets.randbits(32) if session is None else session & 0xFFFFFFFF
        self.max_delay_ms, self.max_bytes = max_delay_ms, max_bytes
        self.header_interval_s = header_interval_s
        self.wall_ms = wall_ms
        self.counter = 0                   # the next packet's counter (sent mod 2**16)
        self.welcome: bytes | None = None  # the HEADER a new subscriber gets first (one frame)
        self._pending: list[bytes] = []
        self._pending_bytes = 0
        self._opened: float | None = None  # when the oldest pending packet was added
        self._offset = 0                   # the pending packets' pts offset
        self._intra = False                # an intra packet is pending
        self._sent_offset: int | None = None
        self._header: bytes | None = None
        self._info: dict | None = None
        self._broadcast_at: float | None = None
        self.stats = {"messages": 0, "packets": 0, "packet_bytes": 0, "wire_bytes": 0, "headers": 0}
        # Sound (spec/wire.md "Audio"): AUDIO messages of their own, aggregated as packets are.
        self.audio_counter = 0
        self._audio: list[bytes] = []
        self._audio_pts = 0                # the first pending audio packet's pts
        self._audio_bytes = 0
        self._audio_opened: float | None = None
        self.audio_stats = {"audio_messages": 0, "audio_packets": 0, "audio_bytes": 0, "audio_wire_bytes": 0}

    # ------------------------------------------------------------ the stream header

    def header(self, stream_header: bytes, info: dict, now: float) -> list[list[bytes]]:
        """Call before every intra packet: a HEADER if one is due (first, changed, or
        ``header_interval_s`` since the last), else nothing. Keeps ``welcome`` current."""
        stream_header = bytes(stream_header)
        info = {**info, "max_delay_ms": self.max_delay_ms}
        changed = stream_header != self._header
        full = changed or info != self._info
        if full:
            self.welcome = wire.header_message(self.session, stream_header, info)[0]
        if not (full or self._broadcast_at is None or now - self._broadcast_at >= self.header_interval_s):
            return []
        # Packets coded with the old header go before the new one.
        out = self.flush(now) if changed else []
        sent_info = info if full else {k: info[k] for k in RECEIVER_INFO_KEYS if k in info}
        self._header, self._info, self._broadcast_at = stream_header, info, now
        self.stats["headers"] += 1
        return out + [self._count(wire.header_message(self.session, stream_header, sent_info, self.counter))]

    # ------------------------------------------------------------ packets

    def packet(self, data: bytes, intra: bool, pts_offset: int, now: float,
               next_at: float | None = None) -> list[list[bytes]]:
        """Add one bitstream packet, ready now; the messages due (this one's, when it
        cannot wait). ``next_at``: when the next packet is expected; if that is after the
        deadline the message goes now (a live source, whose caller waits for its next
        packet rather than for the deadline, keeps the bound so)."""
        data = bytes(data)
        out = []
        if self._pending and (pts_offset != self._offset
                              or len(self._pending) == wire.MAX_PACKETS_PER_MESSAGE
                              or self._pending_bytes + len(data) > self.max_bytes):
            out += self.flush(now)            # a message never spans a pts offset change
        if not self._pending:
            self._opened, self._offset = now, pts_offset
        self._pending.append(data)
        self._pending_bytes += len(data)
        self._intra |= bool(intra)
        if (self.max_delay_ms == 0 or now >= self._video_deadline() or self._pending_bytes >= self.max_bytes
                or len(self._pending) == wire.MAX_PACKETS_PER_MESSAGE
                or (next_at is not None and next_at > self._video_deadline())):
            out += self._flush_video(now)
        return out

    def _video_deadline(self) -> float:
        if self._opened is None:
            return math.inf
        return self._opened + self.max_delay_ms / 1000.0

    def deadline(self) -> float:
        """When the pending packets (or audio packets) must go (``flush``); infinity if none is pending."""
        audio = math.inf if self._audio_opened is None else self._audio_opened + self.max_delay_ms / 1000.0
        return min(self._video_deadline(), audio)

    def flush(self, now: float | None = None) -> list[list[bytes]]:
        """The pending packets as one message, then the pending audio packets as one (none
        if nothing is pending)."""
        return self._flush_video(now) + self._flush_audio()

    # ------------------------------------------------------------ sound

    def audio(self, pts: int, data: bytes, now: float) -> list[list[bytes]]:
        """Add one Opus packet (20 ms from ``pts``, 48 kHz samples on the session's timeline),
        ready now; the AUDIO messages due. Held back as packets are (``max_delay_ms``, 16 a
        message, ``max_bytes``); a message holds consecutive packets only."""
        from facecast.net.audio import FRAME_SAMPLES, MAX_AUDIO_PACKETS

        data = bytes(data)
        out = []
        if self._audio and (pts != self._audio_pts + FRAME_SAMPLES * len(self._audio)
                            or len(self._audio) == MAX_AUDIO_PACKETS
                            or self._audio_bytes + len(data) > self.max_bytes):
            out += self._flush_audio()
        if not self._audio:
            self._audio_opened, self._audio_pts = now, pts
        self._audio.append(data)
        self._audio_bytes += len(data)
        if (self.max_delay_ms == 0 or now >= self._audio_opened + self.max_delay_ms / 1000.0
                or len(self._audio) == MAX_AUDIO_PACKETS or self._audio_bytes >= self.max_bytes):
            out += self._flush_audio()
        return out

    def _flush_audio(self) -> list[list[bytes]]:
        if not self._audio:
            return []
        from facecast.net.audio import audio_message

        message = audio_message(self.audio_counter, self.wall_ms(), self._audio_pts, self._audio)
        self.audio_counter = (self.audio_counter + len(self._audio)) & 0xFFFFFFFF
        self.audio_stats["audio_messages"] += 1
        self.audio_stats["audio_packets"] += len(self._audio)
        self.audio_stats["audio_bytes"] += self._audio_bytes
        self.audio_stats["audio_wire_bytes"] += len(message[0])
        self._audio, self._audio_bytes, self._audio_opened = [], 0, None
        return [self._count(message)]

    def _flush_video(self, now: float | None = None) -> list[list[bytes]]:
        if not self._pending:
            return []
        # The offset goes with every message that holds an intra packet (a receiver may
        # start there) and with any whose offset is not the last one sent.
        offset = self._offset if (self._intra or self._offset != self._sent_offset) else None
        message = wire.packet_message(self.counter, self.wall_ms(), self._pending, offset)
        if offset is not None:
            self._sent_offset = offset
        self.counter = (self.counter + len(self._pending)) & 0xFFFFFFFF
        self.stats["packets"] += len(self._pending)
        self.stats["packet_bytes"] += self._pending_bytes
        self._pending, self._pending_bytes, self._opened, self._intra = [], 0, None, False
        return [self._count(message)]

    def end(self, now: float | None = None) -> list[list[bytes]]:
        """The pending packets, then END: the stream is over."""
        return self.flush(now) + [self._count(wire.end_message(self.session))]

    def _count(self, message: list[bytes]) -> list[bytes]:
        self.stats["messages"] += 1
        self.stats["wire_bytes"] += sum(len(f) for f in message)
        return message


def timed_messages(batcher: Batcher, stream_header: bytes, info: dict, items: Iterable,
                   wall_ms_at: Callable[[float], int] = lambda t: round(t * 1000),
                   end: bool = False) -> Iterator[tuple[float, list[bytes]]]:
    """(send time, message) of a paced stream: ``items`` are (time ready, Packet, pts
    offset) in time order, times in seconds on any clock. Each batch goes at its
    deadline or when a packet fills it, a HEADER before an intra packet when the
    batcher says so; send times are stamped ``wall_ms_at(time)``. What a publisher does
    in real time, computed ahead: ``player/offline.py`` plays it on a virtual clock, the
    tests and benchmarks send each message at its time."""
    now = [0.0]
    batcher.wall_ms = lambda: wall_ms_at(now[0])

    def at(t, messages):
        return [(t, m) for m in messages]

    for t, packet, offset in items:
        while batcher.deadline() < t:               # a batch due before this packet is ready
            deadline = batcher.deadline()
            now[0] = deadline
            yield from at(deadline, batcher.flush(deadline))
        now[0] = t
        if packet.intra:
            yield from at(t, batcher.header(stream_header, info, t))
        yield from at(t, batcher.packet(bytes(packet), packet.intra, offset, t))
    if batcher.deadline() < math.inf:
        deadline = batcher.deadline()
        now[0] = deadline
        yield from at(deadline, batcher.end(deadline) if end else batcher.flush(deadline))
    elif end:
        yield from at(now[0], batcher.end(now[0]))
