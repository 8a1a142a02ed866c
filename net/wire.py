"""The wire messages of a facecast broadcast (spec/wire.md): build and parse, checked.

Two versions share the broadcast socket; a receiver reads both, a publisher sends 2.

**Version 2** (``header_message``, ``packet_message``, ``end_message``; sent through
``net/batch.py``'s ``Batcher``) is one ZeroMQ frame per message, starting with the
byte ``0xF2`` (the subscription prefix ``TOPIC2``), then a kind byte:

=========  ====  ===========================================================
kind       code  after the kind byte
=========  ====  ===========================================================
HEADER     1     session (u32), [counter (u16)], the stream header, [an info map]
PACKET     2     counter (u16), send time (u16 ms), [pts offset], 1..16 bitstream packets
END        3     session (u32)
AUDIO      0     kind byte 0x01: counter, send time, pts, 1..16 Opus packets (below; Opus: net/audio.py)
=========  ====  ===========================================================

A PACKET message carries several packets when the publisher aggregates them
(``--max-delay``), so a 2 kbit/s stream is not buried under per-frame envelopes.

**Version 1** (``Envelope``, ``build_header_message``, ``build_packet_message``,
``build_end_message``) puts a fixed 32-byte envelope (prefix ``TOPIC``, ``"FCNW"``) in
front of one packet per message; receivers still accept it (spec/wire.md says why).

The model service (a ROUTER socket beside the PUB socket) answers 36-byte
**model requests** with a 32-byte **model reply** frame and one chunk frame.

Parsers check every size before touching content and raise ``WireError``
(a ``FacecastError`` and ``ValueError``) naming the field; a receiver counts
and drops such messages, never dies of them. No pickle: fixed little-endian
structs, LEB128 lengths, and msgpack for the one extensible map.
"""

from __future__ import annotations

import struct
import time
from dataclasses import dataclass, field

import msgpack
from facecast.codec.bitstream import HEADER_MAX_BYTES, HEADER_MIN_BYTES, uleb128

from facecast.errors import FacecastError

__all__ = [
    "AUDIO",
    "AUDIO_KIND_BYTE",
    "AudioMessage",
    "FRAME_CODES",
    "MAX_AUDIO_PACKETS",
    "MAX_AUDIO_PACKET_BYTES",
    "MAX_AUDIO_PTS",
    "audio_message",
    "parse_audio",
    "BAD_REQUEST",
    "COUNTER_MOD",
    "END",
    "ENVELOPE_BYTES",
    "HEADER",
    "KINDS",
    "MAX_BATCH_PAYLOAD",
    "MAX_CHUNK_BYTES",
    "MAX_DELAY_MS",
    "MAX_INFO_BYTES",
    "MAX_MESSAGE_BYTES",
    "MAX_MODEL_BYTES",
    "MAX_PACKETS_PER_MESSAGE",
    "MAX_PACKET_BYTES",
    "MAX_PTS_OFFSET",
    "OK",
    "PACKET",
    "TOPIC",
    "TOPIC2",
    "TOPICS",
    "UNKNOWN_MODEL",
    "Envelope",
    "Envelope2",
    "Message",
    "ModelReply",
    "ModelRequest",
    "WireError",
    "build_end_message",
    "build_header_message",
    "build_packet_message",
    "encode_info",
    "end_message",
    "header_message",
    "packet_message",
    "parse_info",
    "parse_message",
    "unwrap_ms",
]


class WireError(FacecastError, ValueError):
    """A wire message is malformed; the message names the frame and field."""


MAGIC = b"FCNW"
VERSION = 1
TOPIC = MAGIC                       # version 1's subscription prefix (its envelope's magic)
HEADER, PACKET, END = 1, 2, 3
KINDS = {HEADER: "HEADER", PACKET: "PACKET", END: "END"}

# magic, version, kind, flags, reserved, session, counter, send_us, pts_offset
_ENVELOPE = struct.Struct("<4sBBBBIIQq")
ENVELOPE_BYTES = _ENVELOPE.size     # 32
STREAM_HEADER_MIN, STREAM_HEADER_MAX = HEADER_MIN_BYTES, HEADER_MAX_BYTES   # spec/bitstream.md, segments included
MAX_PACKET_BYTES = 65535
MAX_INFO_BYTES = 1024
MAX_FRAMES = 3                      # the most frames any version-1 message has
MAX_PTS_OFFSET = (1 << 40) - 1
MAX_DELAY_MS = 1000                 # the most a publisher may hold a packet back (info max_delay_ms)
INFO_KEYS = {"model_port": int, "model_bytes": int, "kbps": float, "intra_frames": int,
             "source": str, "max_delay_ms": int,
             # the stream's sound (spec/wire.md "Audio"; net/audio.py): announced, informative
             "audio_codec": str, "audio_rate": int, "audio_channels": int, "audio_kbps": float}

# ---------------------------------------------------------------- version 2: constants

MAGIC2 = 0xF2                       # "facecast wire 2": byte 0 of every version-2 message
VERSION2 = 2
TOPIC2 = bytes([MAGIC2])            # version 2's subscription prefix
TOPICS = (TOPIC2, TOPIC)            # a SUB socket subscribes to each: every version a receiver reads
MAX_PACKETS_PER_MESSAGE = 16        # the kind byte's 4-bit count
MAX_BATCH_PAYLOAD = MAX_PACKET_BYTES          # the packets of one message, together
# kind byte, counter, send time, pts offset (6), 15 lengths of 3 bytes, the payload
MAX_MESSAGE_BYTES = 2 + 2 + 2 + 6 + 3 * (MAX_PACKETS_PER_MESSAGE - 1) + MAX_BATCH_PAYLOAD
COUNTER_MOD = 1 << 16               # version-2 counters are sent mod 2**16
_FLAG_OFFSET = 0x20                 # PACKET: a pts offset follows
_FLAG_COUNTER = 0x20                # HEADER: a counter follows the session
_FLAG_INFO = 0x10                   # HEADER: an info map follows the stream header
_MAX_LENGTH_BYTES = 3               # a LEB128 length (1..65535)
_MAX_OFFSET_BYTES = 6               # a LEB128 pts offset (0..2**40-1)
AUDIO = 0                           # Envelope2.kind of an AUDIO message (net/audio.py)
AUDIO_KIND_BYTE = 0x01              # its kind byte: kind bits 00, flags 000001; other 00 bytes reserved


@dataclass(frozen=True)
class Envelope:
    """The first frame of every version-1 broadcast message."""

    kind: int
    session: int          # a random u32 per publisher run: a change means a restart
    counter: int          # index of the packet this message carries (HEADER: of the next one), mod 2**32
    send_us: int          # the publisher's clock (microseconds since the Unix epoch) at sending
    pts_offset: int = 0   # added to the bitstream's pts (a looped file starts its pts again)

    def to_bytes(self) -> bytes:
        return _ENVELOPE.pack(MAGIC, VERSION, self.kind, 0, 0, self.session & 0xFFFFFFFF,
                              self.counter & 0xFFFFFFFF, self.send_us, self.pts_offset)


@dataclass(frozen=True)
class Envelope2:
    """What a version-2 message says besides its payload; None where its kind carries nothing.

    ``counter`` is mod 2**16 (PACKET: its first packet's; HEADER: the next packet's, if
    sent); ``send_us`` is the 16-bit millisecond send time unwrapped against the
    receiver's clock (spec/wire.md); ``pts_offset`` None means "as before in this session".
    """

    kind: int
    session: int | None = None       # HEADER and END
    counter: int | None = None
    send_us: int | None = None       # PACKET
    pts_offset: int | None = None    # PACKET, when the O flag is set
    count: int = 0                   # PACKET: packets carried


@dataclass(frozen=True)
class Message:
    """A parsed broadcast message: its envelope and payload (bytes), of either version."""

    envelope: Envelope | Envelope2
    stream_header: bytes = b""    # HEADER
    info: dict = field(default_factory=dict)   # HEADER (version 2: empty if none was sent)
    packets: tuple[bytes, ...] = ()            # PACKET
    version: int = VERSION
    has_info: bool = True         # HEADER: whether an info map came (version 1: always)
    audio: object | None = None   # AUDIO: a net/audio.py AudioMessage

    @property
    def packet(self) -> bytes:
        """The first (in version 1 the only) packet; b"" for a HEADER or END."""
        return self.packets[0] if self.packets else b""


# ---------------------------------------------------------------- version 1

def encode_info(info: dict) -> bytes:
    """The info map as sent: the known keys only, sorted, msgpack."""
    blob = msgpack.packb({k: info[k] for k in sorted(info) if k in INFO_KEYS}, use_bin_type=True)
    if len(blob) > MAX_INFO_BYTES:
        raise WireError(f"info: {len(blob)} bytes, at most {MAX_INFO_BYTES}")
    return blob


def build_header_message(env: Envelope, stream_header: bytes, info: dict) -> list[bytes]:
    return [env.to_bytes(), bytes(stream_header), encode_info(info)]


def build_packet_message(env: Envelope, packet: bytes) -> list[bytes]:
    return [env.to_bytes(), bytes(packet)]


def build_end_message(env: Envelope) -> list[bytes]:
    return [env.to_bytes()]


def parse_envelope(frame: bytes) -> Envelope:
    if len(frame) != ENVELOPE_BYTES:
        raise WireError(f"envelope: {len(frame)} bytes, must be {ENVELOPE_BYTES}")
    magic, version, kind, flags, reserved, session, counter, send_us, pts_offset = _ENVELOPE.unpack(frame)
    if magic != MAGIC:
        raise WireError(f"envelope magic: {magic!r} is not {MAGIC!r}")
    if version != VERSION:
        raise WireError(f"envelope version: {version}, this receiver reads {VERSION} (and 2)")
    if kind not in KINDS:
        raise WireError(f"envelope kind: {kind} is not one of {sorted(KINDS)}")
    if flags or reserved:
        raise WireError("envelope flags/reserved: must be zero in version 1")
    if pts_offset < 0 or pts_offset > MAX_PTS_OFFSET:
        raise WireError(f"envelope pts_offset: {pts_offset} is outside 0..2**40-1")
    return Envelope(kind, session, counter, send_us, pts_offset)


def parse_info(blob: bytes) -> dict:
    """The HEADER's info map: known keys of the right type kept, unknown keys ignored."""
    if len(blob) > MAX_INFO_BYTES:
        raise WireError(f"info: {len(blob)} bytes, at most {MAX_INFO_BYTES}")
    try:
        raw = msgpack.unpackb(blob, raw=False, strict_map_key=True,
                              max_str_len=256, max_bin_len=256, max_array_len=16, max_map_len=32,
                              max_ext_len=0)
    except Exception as exc:  # noqa: BLE001 - msgpack raises several unrelated types on bad bytes
        raise WireError(f"info: not a msgpack map: {type(exc).__name__}") from None
    if not isinstance(raw, dict):
        raise WireError(f"info: a msgpack {type(raw).__name__}, expected a map")
    info = {}
    for key, kind in INFO_KEYS.items():
        value = raw.get(key)
        if value is None:
            continue
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, kind) or isinstance(value, bool):
            raise WireError(f"info {key}: {type(value).__name__}, expected {kind.__name__}")
        info[key] = value
    port = info.get("model_port")
    if port is not None and not 0 <= port <= 65535:
        raise WireError(f"info model_port: {port} is outside 0..65535")
    if info.get("model_bytes", 0) < 0:
        raise WireError("info model_bytes: negative")
    if not 0 <= info.get("max_delay_ms", 0) <= MAX_DELAY_MS:
        raise WireError(f"info max_delay_ms: {info['max_delay_ms']} is outside 0..{MAX_DELAY_MS}")
    return info


def _parse_v1(frames: list[bytes]) -> Message:
    if len(frames) > MAX_FRAMES:
        raise WireError(f"message: {len(frames)} frames, a broadcast message has 1..{MAX_FRAMES}")
    env = parse_envelope(bytes(frames[0]))
    rest = [bytes(f) for f in frames[1:]]
    if env.kind == HEADER:
        if len(rest) != 2:
            raise WireError(f"HEADER: {len(rest)} frames after the envelope, expected 2")
        if not STREAM_HEADER_MIN <= len(rest[0]) <= STREAM_HEADER_MAX:
            raise WireError(f"HEADER stream header: {len(rest[0])} bytes, must be "
                            f"{STREAM_HEADER_MIN}..{STREAM_HEADER_MAX}")
        return Message(env, stream_header=rest[0], info=parse_info(rest[1]))
    if env.kind == PACKET:
        if len(rest) != 1:
            raise WireError(f"PACKET: {len(rest)} frames after the envelope, expected 1")
        if not 1 <= len(rest[0]) <= MAX_PACKET_BYTES:
            raise WireError(f"PACKET packet: {len(rest[0])} bytes, must be 1..{MAX_PACKET_BYTES}")
        return Message(env, packets=(rest[0],))
    if rest:
        raise WireError(f"END: {len(rest)} frames after the envelope, expected none")
    return Message(env)


# ---------------------------------------------------------------- version 2: building

def packet_message(counter: int, send_ms: int, packets, pts_offset: int | None = None) -> list[bytes]:
    """A version-2 PACKET message: ``packets`` (1..16 bitstream packets, in order) with the
    first one's ``counter`` and the send time ``send_ms`` (both sent mod 2**16); the pts
    offset only if given (spec: every message carrying an intra packet gives it)."""
    packets = [bytes(p) for p in packets]
    if not 1 <= len(packets) <= MAX_PACKETS_PER_MESSAGE:
        raise WireError(f"PACKET: {len(packets)} packets, a message carries 1..{MAX_PACKETS_PER_MESSAGE}")
    if any(not 1 <= len(p) <= MAX_PACKET_BYTES for p in packets):
        raise WireError(f"PACKET packet: every packet is 1..{MAX_PACKET_BYTES} bytes")
    if sum(map(len, packets)) > MAX_BATCH_PAYLOAD:
        raise WireError(f"PACKET: {sum(map(len, packets))} bytes of packets, at most {MAX_BATCH_PAYLOAD}")
    flags = len(packets) - 1
    tail = b""
    if pts_offset is not None:
        if not 0 <= pts_offset <= MAX_PTS_OFFSET:
            raise WireError(f"envelope pts_offset: {pts_offset} is outside 0..2**40-1")
        flags |= _FLAG_OFFSET
        tail = uleb128(pts_offset)
    head = struct.pack("<BBHH", MAGIC2, (PACKET << 6) | flags, counter % COUNTER_MOD, send_ms % COUNTER_MOD)
    lengths = b"".join(uleb128(len(p)) for p in packets[:-1])
    return [head + tail + lengths + b"".join(packets)]


def header_message(session: int, stream_header: bytes, info: dict | None = None,
                   counter: int | None = None) -> list[bytes]:
    """A version-2 HEADER message; ``info`` (the known keys) and ``counter`` (of the next
    packet, sent mod 2**16) only if given."""
    stream_header = bytes(stream_header)
    if not STREAM_HEADER_MIN <= len(stream_header) <= STREAM_HEADER_MAX:
        raise WireError(f"HEADER stream header: {len(stream_header)} bytes, must be "
                        f"{STREAM_HEADER_MIN}..{STREAM_HEADER_MAX}")
    flags = (_FLAG_COUNTER if counter is not None else 0) | (_FLAG_INFO if info is not None else 0)
    out = struct.pack("<BBI", MAGIC2, (HEADER << 6) | flags, session & 0xFFFFFFFF)
    if counter is not None:
        out += struct.pack("<H", counter % COUNTER_MOD)
    out += uleb128(len(stream_header)) + stream_header
    if info is not None:
        out += encode_info(info)
    return [out]


def end_message(session: int) -> list[bytes]:
    """A version-2 END message: the session's stream has ended."""
    return [struct.pack("<BBI", MAGIC2, END << 6, session & 0xFFFFFFFF)]


# ---------------------------------------------------------------- version 2: parsing

def unwrap_ms(ms16: int, now_ms: int) -> int:
    """The time, in ms since the Unix epoch, that is ``ms16`` mod 2**16 and nearest ``now_ms``."""
    step = (ms16 - now_ms) % COUNTER_MOD
    return now_ms + (step - COUNTER_MOD if step >= COUNTER_MOD // 2 else step)


def _readuleb128(data: bytes, pos: int, max_bytes: int, name: str) -> tuple[int, int]:
    """(value, position after it) of the LEB128 number at ``pos``, at most ``max_bytes`` long."""
    value = 0
    for k in range(max_bytes):
        if pos + k >= len(data):
            raise WireError(f"{name}: the message ends inside it")
        byte = data[pos + k]
        value |= (byte & 0x7F) << (7 * k)
        if not byte & 0x80:
            return value, pos + k + 1
    raise WireError(f"{name}: longer than {max_bytes} bytes")


def _parse_v2_packet(data: bytes, flags: int, now_ms: int) -> Message:
    if flags & 0x10:
        raise WireError("envelope flags: PACKET bit 4 must be zero")
    if len(data) < 6:
        raise WireError(f"PACKET: {len(data)} bytes, at least 7 with one packet")
    count = (flags & 0x0F) + 1
    counter, ms16 = struct.unpack_from("<HH", data, 2)
    pos, pts_offset = 6, None
    if flags & _FLAG_OFFSET:
        pts_offset, pos = _readuleb128(data, pos, _MAX_OFFSET_BYTES, "envelope pts_offset")
        if pts_offset > MAX_PTS_OFFSET:
            raise WireError(f"envelope pts_offset: {pts_offset} is outside 0..2**40-1")
    lengths = []
    for _ in range(count - 1):
        n, pos = _readuleb128(data, pos, _MAX_LENGTH_BYTES, "PACKET length")
        if not 1 <= n <= MAX_PACKET_BYTES:
            raise WireError(f"PACKET length: {n}, must be 1..{MAX_PACKET_BYTES}")
        lengths.append(n)
    last = len(data) - pos - sum(lengths)
    if not 1 <= last <= MAX_PACKET_BYTES:
        raise WireError(f"PACKET packet: the last packet is {last} bytes, must be 1..{MAX_PACKET_BYTES}")
    if sum(lengths) + last > MAX_BATCH_PAYLOAD:
        raise WireError(f"PACKET: {sum(lengths) + last} bytes of packets, at most {MAX_BATCH_PAYLOAD}")
    packets = []
    for n in lengths + [last]:
        packets.append(data[pos:pos + n])
        pos += n
    env = Envelope2(PACKET, counter=counter, send_us=unwrap_ms(ms16, now_ms) * 1000,
                    pts_offset=pts_offset, count=count)
    return Message(env, packets=tuple(packets), version=VERSION2)


def _parse_v2_header(data: bytes, flags: int) -> Message:
    if flags & 0x0F:
        raise WireError("envelope flags: HEADER bits 3..0 must be zero")
    if len(data) < 6:
        raise WireError(f"HEADER: {len(data)} bytes, too short for its session")
    (session,) = struct.unpack_from("<I", data, 2)
    pos, counter = 6, None
    if flags & _FLAG_COUNTER:
        if len(data) < 8:
            raise WireError(f"HEADER: {len(data)} bytes, too short for its counter")
        (counter,) = struct.unpack_from("<H", data, 6)
        pos = 8
    size, pos = _readuleb128(data, pos, _MAX_LENGTH_BYTES, "HEADER stream header length")
    if not STREAM_HEADER_MIN <= size <= STREAM_HEADER_MAX:
        raise WireError(f"HEADER stream header: {size} bytes, must be {STREAM_HEADER_MIN}..{STREAM_HEADER_MAX}")
    if pos + size > len(data):
        raise WireError(f"HEADER stream header: {size} bytes, the message holds {len(data) - pos}")
    stream_header, rest = data[pos:pos + size], data[pos + size:]
    if flags & _FLAG_INFO:
        if not rest:
            raise WireError("info: flagged but empty")
        info = parse_info(rest)
    elif rest:
        raise WireError(f"HEADER: {len(rest)} bytes after the stream header and no info flag")
    else:
        info = {}
    env = Envelope2(HEADER, session=session, counter=counter)
    return Message(env, stream_header=stream_header, info=info, version=VERSION2,
                   has_info=bool(flags & _FLAG_INFO))


def _parse_v2(frames: list[bytes], now_ms: int | None) -> Message:
    if len(frames) != 1:
        raise WireError(f"message: {len(frames)} frames, a version-2 message is 1")
    data = bytes(frames[0])
    if len(data) > MAX_MESSAGE_BYTES:
        raise WireError(f"message: {len(data)} bytes, at most {MAX_MESSAGE_BYTES}")
    if len(data) < 2:
        raise WireError(f"envelope: {len(data)} bytes, a version-2 message has at least 2")
    kind, flags = data[1] >> 6, data[1] & 0x3F
    if data[1] == AUDIO_KIND_BYTE:                 # kind 00, flags 000001 (spec/wire.md "Audio")
        audio = parse_audio(data, time.time_ns() // 1_000_000 if now_ms is None else now_ms)
        env = Envelope2(AUDIO, counter=audio.counter, send_us=audio.send_us, count=len(audio.packets))
        return Message(env, version=VERSION2, audio=audio)
    if kind not in KINDS:
        raise WireError(f"envelope kind: {kind} is not one of {sorted(KINDS)}")
    if kind == PACKET:
        return _parse_v2_packet(data, flags, time.time_ns() // 1_000_000 if now_ms is None else now_ms)
    if kind == HEADER:
        return _parse_v2_header(data, flags)
    if flags:
        raise WireError("envelope flags: END has none")
    if len(data) != 6:
        raise WireError(f"END: {len(data)} bytes, must be 6")
    return Message(Envelope2(END, session=struct.unpack_from("<I", data, 2)[0]), version=VERSION2)


def parse_message(frames: list[bytes], now_ms: int | None = None) -> Message:
    """One broadcast message from its frames, of either version; WireError on anything malformed.

    Checks sizes only (and the info map): the stream header and packet bytes are
    the bitstream decoder's to check, which it does field by field. ``now_ms`` (default
    the clock) is the receiver's time, against which a version-2 send time is unwrapped.
    """
    if not frames:
        raise WireError(f"message: 0 frames, a broadcast message has 1..{MAX_FRAMES}")
    if bytes(frames[0][:1]) == TOPIC2:
        return _parse_v2(frames, now_ms)
    return _parse_v1(frames)


# ---------------------------------------------------------------- the model service

REQUEST_MAGIC, REPLY_MAGIC = b"FCMQ", b"FCMR"
_REQUEST = struct.Struct("<4sB3x16sQI")      # magic, version, model id, offset, length: 36 bytes
_REPLY = struct.Struct("<4sBB2xQQ8x")        # magic, version, status, total, offset: 32 bytes
OK, UNKNOWN_MODEL, BAD_REQUEST = 0, 1, 2
MAX_CHUNK_BYTES = 1 << 20
MAX_MODEL_BYTES = 1 << 30


@dataclass(frozen=True)
class ModelRequest:
    """Ask for ``length`` bytes of model ``model_id``'s file from byte ``offset``."""

    model_id: str
    offset: int
    length: int

    def to_bytes(self) -> bytes:
        return _REQUEST.pack(REQUEST_MAGIC, VERSION, bytes.fromhex(self.model_id), self.offset, self.length)

    @classmethod
    def from_bytes(cls, data: bytes) -> ModelRequest:
        if len(data) != _REQUEST.size:
            raise WireError(f"model request: {len(data)} bytes, must be {_REQUEST.size}")
        magic, version, mid, offset, length = _REQUEST.unpack(data)
        if magic != REQUEST_MAGIC or version != VERSION:
            raise WireError("model request: wrong magic or version")
        if not 1 <= length <= MAX_CHUNK_BYTES:
            raise WireError(f"model request length: {length}, must be 1..{MAX_CHUNK_BYTES}")
        return cls(mid.hex(), offset, length)


@dataclass(frozen=True)
class ModelReply:
    """The answer: a status, the file's total size, and the chunk's offset (its bytes follow)."""

    status: int
    total: int
    offset: int

    def to_bytes(self) -> bytes:
        return _REPLY.pack(REPLY_MAGIC, VERSION, self.status, self.total, self.offset)

    @classmethod
    def from_bytes(cls, data: bytes) -> ModelReply:
        if len(data) != _REPLY.size:
            raise WireError(f"model reply: {len(data)} bytes, must be {_REPLY.size}")
        magic, version, status, total, offset = _REPLY.unpack(data)
        if magic != REPLY_MAGIC or version != VERSION:
            raise WireError("model reply: wrong magic or version")
        if status not in (OK, UNKNOWN_MODEL, BAD_REQUEST):
            raise WireError(f"model reply status: {status}")
        if total > MAX_MODEL_BYTES:
            raise WireError(f"model reply total: {total} bytes, at most {MAX_MODEL_BYTES}")
        return cls(status, total, offset)


# ---------------------------------------------------------------- the AUDIO message (spec "Audio")

MAX_AUDIO_PACKETS = 16             # packets a message (the count's 4 bits)
MAX_AUDIO_PACKET_BYTES = 1275      # RFC 6716 3.2.1: the largest frame
MAX_AUDIO_PTS = (1 << 40) - 1      # 265 days at 48 kHz
FRAME_SAMPLES_DEFAULT = 960        # 20 ms
# The packet durations a message may state (bits 7..4 of its format byte): Opus's frame sizes.
FRAME_CODES = {0: 120, 1: 240, 2: 480, 3: 960, 4: 1920, 5: 2880}
_CODE_OF = {v: k for k, v in FRAME_CODES.items()}
_MAX_AUDIO_PTS_BYTES = 6

@dataclass(frozen=True)
class AudioMessage:
    """A parsed AUDIO message: packet ``i`` starts at ``pts + i * frame_samples``."""

    counter: int                    # the first packet's audio counter, mod 2**16
    send_us: int                    # the send time unwrapped against the receiver's clock
    pts: int                        # 48 kHz samples on the session's timeline
    frame_samples: int              # every packet's duration, in samples
    packets: tuple[bytes, ...]


def audio_message(counter: int, send_ms: int, pts: int, packets, frame_samples: int = FRAME_SAMPLES_DEFAULT) -> list[bytes]:
    """An AUDIO message (one frame): ``packets`` (1..16 Opus packets of ``frame_samples``
    each, in order), the first one's ``counter`` and ``pts``, sent at ``send_ms``."""
    packets = [bytes(p) for p in packets]
    if not 1 <= len(packets) <= MAX_AUDIO_PACKETS:
        raise WireError(f"AUDIO: {len(packets)} packets, a message carries 1..{MAX_AUDIO_PACKETS}")
    if any(not 1 <= len(p) <= MAX_AUDIO_PACKET_BYTES for p in packets):
        raise WireError(f"AUDIO packet: every packet is 1..{MAX_AUDIO_PACKET_BYTES} bytes")
    if frame_samples not in _CODE_OF:
        raise WireError(f"AUDIO frame: {frame_samples} samples, one of {sorted(_CODE_OF)}")
    if not 0 <= pts <= MAX_AUDIO_PTS:
        raise WireError(f"AUDIO pts: {pts} is outside 0..2**40-1")
    head = struct.pack("<BBHH", MAGIC2, AUDIO_KIND_BYTE, counter % COUNTER_MOD,
                       send_ms % COUNTER_MOD)
    fmt = bytes([(_CODE_OF[frame_samples] << 4) | (len(packets) - 1)])
    lengths = b"".join(uleb128(len(p)) for p in packets[:-1])
    return [head + uleb128(pts) + fmt + lengths + b"".join(packets)]


def parse_audio(data: bytes, now_ms: int) -> AudioMessage:
    """An AUDIO message's fields (its kind byte already read as 0x01); WireError naming the
    field otherwise (checks A1..A5 of spec/wire.md)."""
    if len(data) < 9:                                                   # A1
        raise WireError(f"AUDIO: {len(data)} bytes, at least 9 with one packet")
    counter, ms16 = struct.unpack_from("<HH", data, 2)
    pts, pos = _readuleb128(data, 6, _MAX_AUDIO_PTS_BYTES, "AUDIO pts")              # A2
    if pts > MAX_AUDIO_PTS:
        raise WireError(f"AUDIO pts: {pts} is outside 0..2**40-1")
    if pos >= len(data):
        raise WireError("AUDIO format: the message ends before it")
    fmt = data[pos]
    pos += 1
    if fmt >> 4 not in FRAME_CODES:                                     # A3
        raise WireError(f"AUDIO format: frame code {fmt >> 4}, one of {sorted(FRAME_CODES)}")
    count = (fmt & 0x0F) + 1
    lengths = []
    for _ in range(count - 1):                                          # A4
        n, pos = _readuleb128(data, pos, 2, "AUDIO length")
        if not 1 <= n <= MAX_AUDIO_PACKET_BYTES:
            raise WireError(f"AUDIO length: {n}, must be 1..{MAX_AUDIO_PACKET_BYTES}")
        lengths.append(n)
    last = len(data) - pos - sum(lengths)
    if not 1 <= last <= MAX_AUDIO_PACKET_BYTES:                         # A5
        raise WireError(f"AUDIO packet: the last packet is {last} bytes, must be "
                             f"1..{MAX_AUDIO_PACKET_BYTES}")
    packets = []
    for n in lengths + [last]:
        packets.append(bytes(data[pos:pos + n]))
        pos += n
    return AudioMessage(counter, unwrap_ms(ms16, now_ms) * 1000, pts, FRAME_CODES[fmt >> 4],
                        tuple(packets))
