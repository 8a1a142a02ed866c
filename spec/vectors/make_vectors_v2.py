"""Write the version-2 test vectors beside this script (spec/bitstream.md, "Test vectors").

    python spec/vectors/make_vectors_v2.py     # writes spec/vectors/v2-*

No model is built, so the vectors are the same on every machine: they reuse the
version-1 vectors' model (model.json: its id and variances; expected-segments.json:
the two made-up segments) and, as the parameters to encode, the frames that
expected.json and expected-segments.json decode to. The encoder's arithmetic is
elementwise binary64 (no BLAS). The version-1 vectors (make_vectors.py) are not
touched.

Each stream exercises intra, predicted and long-term packets, regular and irregular
long-term packets (a pts gap, a quantiser change, a frame count unlike the
reference's), several frames a packet, and a repeat. ``v2-expected.json`` also holds
loss scenarios: packets dropped, and for each packet that remains either the frames a
decoder must give (those of the lossless decode) or the error name it must refuse it
with; and, informative, what the reference decoder's concealment gives.
``v2-invalid.json`` holds inputs a decoder must reject, as invalid.json does. The
script checks every vector against the reference decoder before writing it.
"""

from __future__ import annotations

import json
import struct
import sys
import zlib
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from facecast.codec import entropy
from facecast.codec.bitstream import (
    CTX_FRAMES,
    P_LONG_TERM,
    P_REGULAR,
    Decoder,
    LongTermCoding,
    SegmentCoding,
    StreamHeader,
    initial_contexts,
    split_stream,
    stream_bytes,
)
from facecast.codec.encoder import EncoderSettings, encode_all

from facecast.errors import BitstreamError
from facecast.params import FrameParams

HERE = Path(__file__).resolve().parent
# A long-term packet every other packet (the others predicted), an intra packet every
# 4 packets of 2 frames, and each intra packet repeated after the packet that follows it.
SPACING, FRAMES_PER_PACKET, RECOVERY, REPEAT = 4, 2, 2, 1
Q_SCHEDULE = {4: 2}               # the long-term packet at pts 4 has its own q
# Lost packets (indices into v2-expected.json's packets) of the loss scenarios: a predicted
# packet (the long-term one after it decodes), a repeat (nothing else lost), the first intra
# packet (its repeat restores the reference), a long-term packet (the predicted one after
# it is refused), an intra packet and its repeat, and an intra packet with the two after it.
SCENARIOS = ([1], [2], [0], [3], [0, 2], [5, 6, 7])


def model_key():
    info = json.loads((HERE / "model.json").read_text())
    seg = json.loads((HERE / "expected-segments.json").read_text())
    return SimpleNamespace(model_id=info["model_id"], combined_variances=np.array(info["combined_variances"]),
                           segment_variances=[np.array(v) for v in seg["segment_variances"]])


def version_1_frames(name: str) -> list[FrameParams]:
    packets = json.loads((HERE / name).read_text())["packets"]
    return [FrameParams(f["pts"], np.array(f["pose"]), np.array(f["c"]),
                        tuple(None if w is None else np.array(w) for w in f.get("segments", ())))
            for p in packets for f in p["frames"]]


def frames_dict(frames: list[FrameParams]) -> list[dict]:
    out = []
    for f in frames:
        d = {"pts": f.pts, "pose": [float(x) for x in f.pose], "c": [float(x) for x in f.c]}
        if f.segments:
            d["segments"] = [None if w is None else [float(x) for x in w] for w in f.segments]
        out.append(d)
    return out


def version_2_header(segments=()) -> StreamHeader:
    """header.bin's fields, with the long-term part (and ``segments``)."""
    v1 = StreamHeader.from_bytes((HERE / "header.bin").read_bytes())
    codes = tuple((3, 2, 1, 0)[i % 4] for i in range(v1.n_c))
    return replace(v1, segments=segments, long_term=LongTermCoding(
        ref_spacing=SPACING, pose_classes=(12, 9, 14, 7), rho_codes=codes,
        segment_rho_codes=tuple(tuple((1, 3, 0)[i % 3] for i in range(s.n)) for s in segments)))


def kind_of(packet) -> str:
    if packet.repeat:
        return "repeat"
    if packet.intra:
        return "intra"
    return "long-term" if entropy.RangeDecoder(packet.data, 1, len(packet.data)).fixed(P_LONG_TERM) == 0 \
        else "predicted"


def encode(header: StreamHeader, key, frames) -> tuple[list, list[dict]]:
    """(packets, their expected.json entries), every frame checked against the encoder."""
    settings = EncoderSettings(header=header, variances=key.combined_variances,
                               segment_variances=tuple(key.segment_variances[:header.n_segments]),
                               intra_interval=SPACING * FRAMES_PER_PACKET,
                               frames_per_packet=FRAMES_PER_PACKET, recovery_interval=RECOVERY,
                               repeat_intra=REPEAT)
    encoder, packets = encode_all(settings, frames, Q_SCHEDULE)
    decoder = Decoder(header.to_bytes(), key)
    entries = []
    for k, p in enumerate(packets):
        got = decoder.decode(p.data)
        for f in got:
            flat = np.concatenate([f.pose, f.c] + [np.zeros(s.n) if w is None else w
                                                   for w, s in zip(f.segments, header.segments)])
            assert np.array_equal(flat, encoder.reconstructions[f.pts])
        entries.append({"index": k, "seq": p.seq, "kind": kind_of(p), "hex": p.data.hex(),
                        "frames": frames_dict(got)})
    kinds = {e["kind"] for e in entries}
    assert kinds == {"intra", "predicted", "long-term", "repeat"}, kinds
    return packets, entries


def scenarios(header: StreamHeader, key, packets, entries) -> list[dict]:
    """Each loss scenario: what a decoder must do with every packet that still arrives."""
    out = []
    for lost in SCENARIOS:
        strict, concealing = Decoder(header, key), Decoder(header, key, conceal=True)
        outcome, concealed = {}, {}
        for k, p in enumerate(packets):
            if k in lost:
                continue
            try:
                got = strict.decode(p.data)
                assert frames_dict(got) == entries[k]["frames"]       # exactly the lossless frames
                outcome[str(k)] = "frames"
            except BitstreamError as exc:
                name = next(n for n in ("reference", "seq", "intra") if str(exc).startswith(n))
                outcome[str(k)] = name
            try:
                got = concealing.decode(p.data)
                if concealing.last_concealed:
                    concealed[str(k)] = frames_dict(got)
            except BitstreamError:
                pass
        out.append({"lost": lost, "outcome": outcome, "concealed (informative)": concealed})
    return out


def with_crc(body: bytes) -> bytes:
    return body + struct.pack("<I", zlib.crc32(body))


def crafted_long_term(seq: int, regular: bool, pts_offset: int = 0, q: int = 0) -> bytes:
    """A long-term packet's first decisions, then one frame of zero residuals (n_c + 4 of them,
    every class's zero flag), written by hand."""
    enc = entropy.RangeEncoder()
    enc.out.append(seq)
    enc.fixed(0, P_LONG_TERM)
    enc.fixed(0 if regular else 1, P_REGULAR)
    if not regular:
        entropy.encode_signed(enc, pts_offset)
        entropy.encode_signed(enc, q)
        entropy.encode_tree(enc, initial_contexts(), CTX_FRAMES, 0, 4)
    return enc.finish()


def invalid_cases(header: StreamHeader, packets, key) -> list[dict]:
    data = header.to_bytes()
    body = bytearray(data[:-4])
    lt = header.size - 4 - (5 + -(-header.n_c // 4))          # where the long-term part starts
    assert header.n_c % 4, "the rho test needs unused bits"

    def patched(offset: int, value: int) -> bytes:
        b = bytearray(body)
        b[offset] = value
        return with_crc(bytes(b))
    first_lt = next(k for k, p in enumerate(packets) if kind_of(p) == "long-term")
    intra = next(k for k, p in enumerate(packets[first_lt:], first_lt) if p.intra and not p.repeat)
    orphan = next(k for k, p in enumerate(packets[intra:], intra) if kind_of(p) == "long-term")
    cases = [
        ("header", "ref_spacing 1", patched(lt, 1), [], "ref_spacing"),
        ("header", "ref_spacing 129", patched(lt, 129), [], "ref_spacing"),
        ("header", "a pose long-term class of 25", patched(lt + 2, 25), [], "pose_ltr_class"),
        ("header", "unused ltr_rho bits set", patched(len(body) - 1, body[-1] | 0xC0), [], "ltr_rho"),
        ("header", "the long-term part cut off", with_crc(bytes(body[:lt])), [], "header: truncated"),
        ("packet", "long-term packet first", packets[first_lt].data, [], "reference"),
        ("packet", "long-term packet whose reference (and its repeat) was lost", packets[orphan].data,
         list(range(intra)), "reference"),
        ("packet", "long-term packet as far as ref_spacing from its reference",
         crafted_long_term((packets[0].seq + SPACING) % 128, True), [0], "reference"),
        ("packet", "an irregular long-term packet starting at its reference's pts",
         crafted_long_term(packets[0].seq + 1, False, -1, 0), [0], "pts"),
        ("packet", "an irregular long-term packet whose q takes a step code past 255",
         crafted_long_term(packets[0].seq + 1, False, 0, 256), [0], "q"),
        ("packet", "long-term packet with its payload cut", packets[first_lt].data[:2], [0], "packet"),
    ]
    out = []
    for what, name, blob, before, field in cases:
        try:
            if what == "header":
                Decoder(StreamHeader.from_bytes(blob), key)
            else:
                decoder = Decoder(data, key)
                for k in before:
                    decoder.decode(packets[k].data)
                decoder.decode(blob)
        except BitstreamError as exc:
            if field not in str(exc):
                raise SystemExit(f"vector {name!r}: error {exc!r} does not name {field!r}")
        else:
            raise SystemExit(f"vector {name!r} was accepted")
        out.append({"what": what, "name": name, "hex": blob.hex(), "decode_first": before,
                    "error_names": field})
    return out


def main() -> int:
    key = model_key()
    header = version_2_header()
    packets, entries = encode(header, key, version_1_frames("expected.json"))
    (HERE / "v2-stream.fcs").write_bytes(stream_bytes(header, packets))
    assert split_stream((HERE / "v2-stream.fcs").read_bytes())[1] == [p.data for p in packets]
    (HERE / "v2-expected.json").write_text(json.dumps({
        "stream_file": "v2-stream.fcs", "model": "model.json",
        "note": "frames exact binary64; 'kind' is informative (the decoder reads it)",
        "packets": entries, "scenarios": scenarios(header, key, packets, entries)}, indent=1) + "\n")
    cases = invalid_cases(header, packets, key)
    (HERE / "v2-invalid.json").write_text(json.dumps(cases, indent=1) + "\n")

    segments = (SegmentCoding(step_code=120, rho_codes=(3, 2, 1)), SegmentCoding(step_code=112, rho_codes=(0, 3)))
    seg_header = version_2_header(segments)
    seg_packets, seg_entries = encode(seg_header, key, version_1_frames("expected-segments.json"))
    (HERE / "v2-stream-segments.fcs").write_bytes(stream_bytes(seg_header, seg_packets))
    (HERE / "v2-expected-segments.json").write_text(json.dumps({
        "stream_file": "v2-stream-segments.fcs", "model": "model.json, with expected-segments.json's "
        "segment_variances", "packets": seg_entries,
        "scenarios": scenarios(seg_header, key, seg_packets, seg_entries)}, indent=1) + "\n")
    print(f"wrote {len(packets)} + {len(seg_packets)} packets, kinds "
          f"{[e['kind'][0] for e in entries]}, {len(cases)} invalid cases", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
