"""The wire messages of a facecast broadcast (spec/wire.md): build and parse, checked.

Every message on a broadcast socket is a ZeroMQ multipart message whose first
frame is a fixed 32-byte **envelope**; the frames after it depend on its kind:

=========  ====  ===========================================================
kind       code  frames after the envelope
=========  ====  ===========================================================
HEADER     1     the stream header (spec/bitstream.md), then an info map (msgpack)
PACKET     2     one bitstream packet
END        3     none: the stream ended (no ``--loop``)
=========  ====  ===========================================================

The model service (a ROUTER socket beside the PUB socket) answers 36-byte
**model requests** with a 32-byte **model reply** frame and one chunk frame.

Parsers check every size before touching content and raise ``WireError``
(a ``FacecastError`` and ``ValueError``) naming the field; a receiver counts
and drops such messages, never dies of them. No pickle: fixed little-endian
structs, and msgpack for the one extensible map.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

import msgpack

from facecast.codec.bitstream import HEADER_MAX_BYTES, HEADER_MIN_BYTES
from facecast.errors import FacecastError

__all__ = ["WireError", "Envelope", "HEADER", "PACKET", "END", "KINDS", "ENVELOPE_BYTES",
           "MAX_INFO_BYTES", "MAX_PACKET_BYTES", "TOPIC", "build_header_message",
           "build_packet_message", "build_end_message", "parse_message", "Message",
           "ModelRequest", "ModelReply", "MAX_CHUNK_BYTES", "MAX_MODEL_BYTES",
           "OK", "UNKNOWN_MODEL", "BAD_REQUEST", "parse_info"]


class WireError(FacecastError, ValueError):
    """A wire message is malformed; the message names the frame and field."""


MAGIC = b"FCNW"
VERSION = 1
TOPIC = MAGIC                       # SUB sockets subscribe to this prefix of the envelope
HEADER, PACKET, END = 1, 2, 3
KINDS = {HEADER: "HEADER", PACKET: "PACKET", END: "END"}

# magic, version, kind, flags, reserved, session, counter, send_us, pts_offset
_ENVELOPE = struct.Struct("<4sBBBBIIQq")
ENVELOPE_BYTES = _ENVELOPE.size     # 32
STREAM_HEADER_MIN, STREAM_HEADER_MAX = HEADER_MIN_BYTES, HEADER_MAX_BYTES   # spec/bitstream.md, segments included
MAX_PACKET_BYTES = 65535
MAX_INFO_BYTES = 1024
MAX_FRAMES = 3                      # the most frames any broadcast message has
INFO_KEYS = {"model_port": int, "model_bytes": int, "kbps": float, "intra_frames": int,
             "source": str}


@dataclass(frozen=True)
class Envelope:
    """The first frame of every broadcast message."""

    kind: int
    session: int          # a random u32 per publisher run: a change means a restart
    counter: int          # index of the packet this message carries (HEADER: of the next one), mod 2**32
    send_us: int          # the publisher's clock (microseconds since the Unix epoch) at sending
    pts_offset: int = 0   # added to the bitstream's pts (a looped file starts its pts again)

    def to_bytes(self) -> bytes:
        return _ENVELOPE.pack(MAGIC, VERSION, self.kind, 0, 0, self.session & 0xFFFFFFFF,
                              self.counter & 0xFFFFFFFF, self.send_us, self.pts_offset)


@dataclass(frozen=True)
class Message:
    """A parsed broadcast message: the envelope and its payload frames (bytes)."""

    envelope: Envelope
    stream_header: bytes = b""    # HEADER
    info: dict = field(default_factory=dict)   # HEADER
    packet: bytes = b""           # PACKET


def build_header_message(env: Envelope, stream_header: bytes, info: dict) -> list[bytes]:
    blob = msgpack.packb({k: info[k] for k in sorted(info) if k in INFO_KEYS}, use_bin_type=True)
    if len(blob) > MAX_INFO_BYTES:
        raise WireError(f"info: {len(blob)} bytes, at most {MAX_INFO_BYTES}")
    return [env.to_bytes(), bytes(stream_header), blob]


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
        raise WireError(f"envelope version: {version}, this receiver reads {VERSION}")
    if kind not in KINDS:
        raise WireError(f"envelope kind: {kind} is not one of {sorted(KINDS)}")
    if flags or reserved:
        raise WireError("envelope flags/reserved: must be zero in version 1")
    if pts_offset < 0 or pts_offset >= 1 << 40:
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
    except Exception as exc:           # msgpack raises several unrelated types on bad bytes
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
    return info


def parse_message(frames: list[bytes]) -> Message:
    """One broadcast message from its frames; WireError on anything malformed.

    Checks sizes only (and the info map): the stream header and packet bytes are
    the bitstream decoder's to check, which it does field by field.
    """
    if not 1 <= len(frames) <= MAX_FRAMES:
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
        return Message(env, packet=rest[0])
    if rest:
        raise WireError(f"END: {len(rest)} frames after the envelope, expected none")
    return Message(env)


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
    def from_bytes(cls, data: bytes) -> "ModelRequest":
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
    def from_bytes(cls, data: bytes) -> "ModelReply":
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
