"""Write the bitstream test vectors beside this script (spec/bitstream.md, "Test vectors").

    python spec/vectors/make_vectors.py        # rewrites spec/vectors/*.bin, *.json, stream.fcs

A model of a small synthetic talker (2 clips of 12 frames) is built on the spot;
the vectors record what a decoder needs of it (model id, combined variances), so
the tests need neither the model nor a build. One stream exercises intra and
predicted packets, a pts gap, a quantiser change and several frames per packet;
``invalid.json`` holds inputs a decoder must reject, each with the field its
error must name. The script checks every vector against the reference decoder
before writing it.
"""

from __future__ import annotations

import json
import struct
import sys
import tempfile
import zlib
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from facecast.codec import entropy
import dataclasses

from facecast.codec.bitstream import Decoder, SegmentCoding, StreamHeader, split_stream, stream_bytes
from facecast.params import FrameParams
from facecast.model.build import build_model
from facecast.codec.encoder import encode_all, frames_of
from facecast.model.combined import project
from facecast.model.modelio import load_model, save_model
from facecast.codec.ratecontrol import plan_stream
from facecast.params import Sequence
from facecast.corpus.reader import iter_labelled_frames, open_corpus
from facecast.errors import BitstreamError
from facecast.corpus.synthetic import write_synthetic_corpus

HERE = Path(__file__).resolve().parent


def synthetic_model_and_params():
    with tempfile.TemporaryDirectory() as tmp:
        root = write_synthetic_corpus(Path(tmp) / "corpus", n_clips=2, n_frames=12, progress=False)
        corpus = open_corpus(root)
        built, _ = build_model(corpus, variance=0.99, progress=False)
        # The corpus path (a fresh temporary folder) would change the id every run.
        built.meta["corpus"] = "synthetic talker, spec/vectors/make_vectors.py"
        save_model(built, Path(tmp) / "model.fcm")           # the id is the file's hash
        model = load_model(Path(tmp) / "model.fcm")
        model_id = model.model_id
        params = [project(model, image, lm) for _, _, image, lm in
                  iter_labelled_frames(corpus, progress=False)]
    pose = np.array([p for p, _ in params])
    c = np.array([c for _, c in params])
    return SimpleNamespace(model_id=model_id, combined_variances=np.array(model.combined_variances),
                           t_combined=model.t_combined, model=model), pose, c


def frames_dict(frames: list[FrameParams]) -> list[dict]:
    out = []
    for f in frames:
        d = {"pts": f.pts, "pose": [float(x) for x in f.pose], "c": [float(x) for x in f.c]}
        if f.segments:
            d["segments"] = [None if w is None else [float(x) for x in w] for w in f.segments]
        out.append(d)
    return out


# The segment stream: two made-up segments (3 and 2 weights) on the same model, so a
# decoder's segment paths are pinned down without a multi-segment model file.
SEGMENT_VARIANCES = ([4.0, 1.0, 0.25], [9.0, 0.5])


def segment_weights(n: int) -> list[tuple]:
    """Per frame, each segment's weights or None: segment 0 open in runs that start in
    intra and in predicted frames, segment 1 open every other frame (so it reopens)."""
    rng = np.random.default_rng(7)
    walk = [np.cumsum(rng.normal(0, 0.4, (n, len(v))), axis=0) * np.sqrt(v) for v in SEGMENT_VARIANCES]
    return [(walk[0][i] if i % 7 in (0, 1, 2, 4) else None,
             walk[1][i] if i % 2 else None) for i in range(n)]


def header_with(header: bytes, offset: int, value: bytes) -> bytes:
    """The header with bytes replaced at ``offset`` and its CRC recomputed."""
    body = bytearray(header[:-4])
    body[offset:offset + len(value)] = value
    return bytes(body) + struct.pack("<I", zlib.crc32(bytes(body)))


def crafted_intra_packet(tables, q: int, first_values: list[int], pts: int = 0) -> bytes:
    """An intra packet of one frame with the given residual indices, written by hand."""
    from facecast.codec.bitstream import CTX_FRAMES, PTS_K, initial_contexts
    enc = entropy.RangeEncoder()
    enc.out.append(0x80)
    probs = initial_contexts()
    entropy.encode_exp_golomb_k(enc, pts, PTS_K)
    entropy.encode_signed(enc, q)
    entropy.encode_tree(enc, probs, CTX_FRAMES, 0, 4)
    for j, v in enumerate(first_values):
        entropy.encode_residual(enc, probs, tables.intra_base[j], tables.intra_rice[j], v)
    return enc.finish()


# The predicted packet at pts 4 changes q (in both streams).
Q_SCHEDULE = {4: 2}


def main() -> int:
    key, pose, c = synthetic_model_and_params()
    # Frames 0..23 with frame 9 missing (a pts gap inside a run of predicted packets).
    keep = [i for i in range(len(pose)) if i != 9]
    seq = Sequence(pose[keep], c[keep], np.array(keep))
    settings = plan_stream(key.model, 6.0, 25, sample=[seq], intra_seconds=0.24,
                           frames_per_packet=4, hold_rate=False)
    encoder, packets = encode_all(settings, seq.frames(), Q_SCHEDULE)
    header = settings.header.to_bytes()
    decoder = Decoder(header, key)
    expected = _expected_packets(decoder, packets, encoder)
    assert any(not p.intra for p in packets) and any(p.intra for p in packets)
    _write_stream(header, packets, settings, key, expected)
    cases = _rejected_cases(_invalid_inputs(header, packets, settings, decoder.tables, key),
                            header, packets, key)
    cases += _rejected_stream_files(_invalid_stream_files(header, settings, packets))
    (HERE / "invalid.json").write_text(json.dumps(cases, indent=1) + "\n")
    _write_segment_stream(settings, seq, keep, key)
    print(f"wrote {len(packets)} packets ({sum(len(p.data) for p in packets)} bytes), "
          f"{len(cases)} invalid cases, header {len(header)} bytes, n_c {settings.header.n_c}",
          file=sys.stderr)
    return 0


def _expected_packets(decoder: Decoder, packets, encoder) -> list[dict]:
    """What the reference decoder gives for each packet, checked against the encoder's own
    reconstructions."""
    expected = []
    for k, p in enumerate(packets):
        frames = decoder.decode(p.data)
        for f in frames:
            assert np.array_equal(np.concatenate([f.pose, f.c]), encoder.reconstructions[f.pts])
        expected.append({"file": f"packet-{k:03d}.bin", "seq": p.seq, "intra": p.intra,
                         "frames": frames_dict(frames)})
    return expected


def _write_stream(header: bytes, packets, settings, key, expected: list[dict]) -> None:
    """header.bin, packet-*.bin, stream.fcs, model.json and expected.json."""
    for old in HERE.glob("packet-*.bin"):
        old.unlink()
    (HERE / "header.bin").write_bytes(header)
    for k, p in enumerate(packets):
        (HERE / f"packet-{k:03d}.bin").write_bytes(p.data)
    (HERE / "stream.fcs").write_bytes(stream_bytes(settings.header, packets))
    (HERE / "model.json").write_text(json.dumps({
        "model_id": key.model_id,
        "combined_variances": [float(v) for v in key.combined_variances],
        "t_combined": key.t_combined,
        "note": "a model of the synthetic talker (2 clips x 12 frames, variance 0.99); "
                "a decoder needs only these two fields of it"}, indent=1) + "\n")
    (HERE / "expected.json").write_text(json.dumps({
        "header": "header.bin", "stream_file": "stream.fcs",
        "header_fields": {"rate": str(settings.header.rate), "n_c": settings.header.n_c,
                          "c_step_code": settings.header.c_step_code,
                          "pose_step_codes": list(settings.header.pose_step_codes),
                          "rho_codes": list(settings.header.rho_codes)},
        "packets": expected}, indent=1) + "\n")


def _invalid_inputs(header: bytes, packets, settings, tables, key) -> list[tuple]:
    """(what, name, bytes, packets to decode first, field the error names, own header or None)
    of each header and packet a decoder must reject."""
    n = 4 + settings.header.n_c
    first_p = next(k for k, p in enumerate(packets) if not p.intra)
    invalid = [
        ("header", "bad magic", b"FCSX" + header[4:], [], "magic"),
        ("header", "version 3", header[:4] + b"\x03" + header[5:], [], "version"),
        ("header", "truncated", header[:30], [], "header: truncated"),
        ("header", "CRC mismatch (a step code changed)",
         header[:27] + bytes([header[27] ^ 1]) + header[28:], [], "crc"),
        ("header", "more than 8 segments", header_with(header, 26, b"\x09"), [], "n_segments"),
        ("header", "segments the model lacks",
         dataclasses.replace(settings.header, segments=(SegmentCoding(100, (1,)),)).to_bytes(), [],
         "n_segments"),
        ("header", "offset above 32", header_with(header, 44, b"\x21"), [], "offset_code"),
        ("header", "rate 0 fps", header_with(header, 21, b"\x00\x00"), [], "rate"),
        ("header", "another model", header_with(header, 5, bytes(16)), [], "model_id"),
        ("header", "trailing byte", header + b"\x00", [], "header"),
        ("packet", "empty", b"", [], "packet: empty"),
        ("packet", "predicted packet first", packets[first_p].data, [], "intra"),
        ("packet", "seq skips a packet", packets[first_p + 1].data if not packets[first_p + 1].intra
         else bytes([packets[first_p].data[0] + 1]) + packets[first_p].data[1:],
         list(range(first_p)), "seq"),
        ("packet", "payload missing", packets[0].data[:1], [], "packet"),
        ("packet", "a byte appended", packets[0].data + b"\xff", [], "packet"),
        ("packet", "first bytes outside the interval", b"\x80\xff\xff\xff\xff\x00", [], "packet"),
        ("packet", "pts prefix too long", b"\x80" + bytes(12), [], "pts"),
        ("packet", "q takes a step code past 255",
         crafted_intra_packet(tables, 256 - int(min(tables.step_codes)), [0] * n), [], "q"),
    ]
    # A header whose pose.a step is the largest and whose intra class has 6 raw bits,
    # so that a legal escape can reach 2**26 steps = 2**41.9.
    big = header_with(header_with(header, 28, b"\xff"), 40, bytes([0xF0 | (header[40] & 15)]))
    big_tables = Decoder(big, key).tables
    past = crafted_intra_packet(big_tables, 0, [1 << 26] + [0] * (n - 1))
    return [case + (None,) for case in invalid] + [("packet", "a value past 2**40", past, [], "pose.a", big)]


def _rejected_cases(inputs: list[tuple], header: bytes, packets, key) -> list[dict]:
    """The cases of invalid.json for ``inputs``, each checked: the reference decoder rejects
    it with an error naming its field."""
    cases = []
    for what, name, data, before, field, own_header in inputs:
        try:
            if what == "header":
                Decoder(StreamHeader.from_bytes(data), key)
            else:
                d = Decoder(own_header or header, key)
                for k in before:
                    d.decode(packets[k].data)
                d.decode(data)
        except BitstreamError as exc:
            if field not in str(exc):
                raise SystemExit(f"vector {name!r}: error {exc!r} does not name {field!r}")
        else:
            raise SystemExit(f"vector {name!r} was accepted")
        case = {"what": what, "name": name, "hex": data.hex(), "decode_first": before,
                "error_names": field}
        if own_header:
            case["header_hex"] = own_header.hex()
        cases.append(case)
    return cases


def _invalid_stream_files(header: bytes, settings, packets) -> list[tuple]:
    """(what, name, bytes, field the error names) of each stream file a reader must reject."""
    stream = stream_bytes(settings.header, packets)
    return [
        ("stream", "a packet cut short", stream[:-1], "truncated"),
        ("stream", "zero length", stream[:len(header)] + b"\x00", "length 0"),
        ("stream", "length of four bytes", stream[:len(header)] + b"\xff\xff\xff\x7f", "longer than 3 bytes"),
    ]


def _rejected_stream_files(files: list[tuple]) -> list[dict]:
    """The cases of invalid.json for stream ``files``, each checked against split_stream."""
    cases = []
    for what, name, data, field in files:
        try:
            split_stream(data)
        except BitstreamError as exc:
            assert field in str(exc), (name, exc)
        else:
            raise SystemExit(f"vector {name!r} was accepted")
        cases.append({"what": what, "name": name, "hex": data.hex(), "decode_first": [],
                      "error_names": field})
    return cases


def _write_segment_stream(settings, seq: Sequence, keep: list[int], key) -> None:
    """stream-segments.fcs and expected-segments.json: the same frames, plus weights of two
    segments."""
    seg_header = dataclasses.replace(settings.header, segments=(
        SegmentCoding(step_code=120, rho_codes=(3, 2, 1)), SegmentCoding(step_code=112, rho_codes=(0, 3))))
    seg_key = SimpleNamespace(model_id=key.model_id, combined_variances=key.combined_variances,
                              segment_variances=[np.array(v) for v in SEGMENT_VARIANCES])
    seg_settings = dataclasses.replace(settings, header=seg_header,
                                       segment_variances=tuple(seg_key.segment_variances))
    weights = segment_weights(len(keep))
    seg_frames = frames_of(seq.pose, seq.c, segments=weights)
    seg_frames = [dataclasses.replace(f, pts=int(p)) for f, p in zip(seg_frames, keep)]
    seg_encoder, seg_packets = encode_all(seg_settings, seg_frames, Q_SCHEDULE)
    seg_decoder = Decoder(seg_header.to_bytes(), seg_key)
    seg_expected = []
    for k, p in enumerate(seg_packets):
        frames = seg_decoder.decode(p.data)
        for f in frames:
            flat = np.concatenate([f.pose, f.c] + [np.zeros(s.n) if w is None else w
                                                   for w, s in zip(f.segments, seg_header.segments)])
            assert np.array_equal(flat, seg_encoder.reconstructions[f.pts])
        seg_expected.append({"seq": p.seq, "intra": p.intra, "frames": frames_dict(frames)})
    assert any(w is not None for f in seg_expected for fr in f["frames"] for w in fr["segments"])
    (HERE / "stream-segments.fcs").write_bytes(stream_bytes(seg_header, seg_packets))
    (HERE / "expected-segments.json").write_text(json.dumps({
        "stream_file": "stream-segments.fcs",
        "segment_variances": [list(v) for v in SEGMENT_VARIANCES],
        "note": "the model of model.json plus two made-up segments with these weight variances",
        "packets": seg_expected}, indent=1) + "\n")


if __name__ == "__main__":
    sys.exit(main())
