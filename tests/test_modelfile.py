"""The model file container (spec/model.md): round trip, determinism, atomicity, refusals."""

from __future__ import annotations

import hashlib
import math
import os
import struct
import time

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from facecast.model import modelfile as mf
from facecast.model.modelfile import MAGIC, VERSION, model_id_of, read_model_file, write_model_file
from facecast.errors import FacecastError, ModelFileError

ALL_DTYPES = ["<f2", "<f4", "<f8", "<i4", "<i8", "<u1", "<u2"]


def sample_arrays() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(7)
    out = {}
    for i, code in enumerate(ALL_DTYPES):
        dt = np.dtype(code)
        if dt.kind == "f":
            a = rng.standard_normal((3, 5)).astype(dt)
        else:
            info = np.iinfo(dt)
            a = rng.integers(info.min, info.max, size=(4, 3), endpoint=True, dtype=dt)
        out[f"a{i}_{dt.name}"] = a
    out["zero_d"] = np.array(2.5, dtype=np.float64)
    out["empty"] = np.zeros((0, 7), dtype=np.float32)
    out["empty1"] = np.zeros(0, dtype=np.uint8)
    out["odd"] = np.arange(5, dtype=np.uint8)  # 5 bytes: the next array needs padding
    out["big_endian"] = np.arange(6, dtype=">i4").reshape(2, 3)
    out["strided"] = np.arange(20, dtype=np.float32).reshape(4, 5)[:, ::2]
    out["fortran"] = np.asfortranarray(np.arange(12, dtype=np.float64).reshape(3, 4))
    out["név ☺"] = np.ones((1, 1, 2), dtype=np.uint16)
    return out


SAMPLE_META = {
    "name": "test model",
    "version": 3,
    "neg": -(2**63),
    "big": 2**64 - 1,
    "ratio": 0.1,
    "inf": float("inf"),
    "flag": True,
    "off": False,
    "none": None,
    "list": [1, 2.0, "three", [4, [5]], {"six": 6}],
    "tuple": (1, (2, 3)),
    "nested": {"z": 1, "a": {"deep": [1.5, -2]}, "ünï": "cödé"},
    "empty_list": [],
    "empty_dict": {},
}
EXPECTED_META = {**SAMPLE_META, "tuple": [1, [2, 3]]}


def nest(depth):
    """A list nested ``depth`` deep."""
    value = 1
    for _ in range(depth):
        value = [value]
    return value


def entry(name, dtype, shape, offset, nbytes):
    return {"dtype": dtype, "name": name, "nbytes": nbytes, "offset": offset, "shape": shape}


def forge(header=None, payload=b"", *, header_bytes=None, version=VERSION, magic=MAGIC, padding=None):
    """A model file from parts, with a correct SHA-256 trailer (tests use sorted dicts)."""
    hb = header_bytes if header_bytes is not None else msgpack.packb(header, use_bin_type=True)
    head = magic + struct.pack("<HI", version, len(hb)) + hb
    pad = (-len(head)) % 64
    head += padding if padding is not None else bytes(pad)
    body = head + payload
    return body + hashlib.sha256(body).digest()


def good_header_and_payload():
    header = {
        "arrays": [entry("a", "<f4", [2, 3], 0, 24), entry("b", "<u1", [3], 64, 3)],
        "meta": {"k": 1},
    }
    payload = np.arange(6, dtype="<f4").tobytes() + bytes(40) + b"\x01\x02\x03"
    return header, payload


def put(tmp_path, data: bytes, name="m.fcm"):
    p = tmp_path / name
    p.write_bytes(data)
    return p


def refuse(path, *fragments, expect=None):
    with pytest.raises(ModelFileError) as ei:
        read_model_file(path, expect=expect)
    msg = str(ei.value)
    assert str(path) in msg
    for f in fragments:
        assert f in msg, msg
    return msg


@pytest.fixture()
def small_file(tmp_path):
    """A small valid file with a header, padding, several arrays and a trailer."""
    arrays = {
        "b": np.arange(5, dtype=np.uint8),
        "c": np.arange(6, dtype=np.float32).reshape(2, 3),
        "d": np.array(7, dtype=np.int64),
    }
    p = tmp_path / "small.fcm"
    write_model_file(p, {"who": "me", "n": [1, 2]}, arrays)
    return p


# ---------------------------------------------------------------- round trip


def test_error_is_a_value_error():
    assert issubclass(ModelFileError, FacecastError) and issubclass(ModelFileError, ValueError)


def test_round_trip_all_dtypes_and_meta(tmp_path):
    arrays = sample_arrays()
    p = tmp_path / "model.fcm"
    mid = write_model_file(p, SAMPLE_META, arrays)
    meta, got, mid2 = read_model_file(p)
    assert mid == mid2 == model_id_of(p)
    # spec/model.md: the id is the first 16 bytes of the SHA-256 of every byte before the
    # trailer, as 32 lowercase hex digits; computed here independently of modelfile.py
    data = p.read_bytes()
    assert mid == hashlib.sha256(data[:-32]).hexdigest()[:32] == data[-32:-16].hex()
    assert meta == EXPECTED_META
    assert type(meta["flag"]) is bool and type(meta["version"]) is int and type(meta["ratio"]) is float
    assert list(got) == sorted(arrays)
    for name, a in arrays.items():
        b = got[name]
        assert b.shape == a.shape, name
        assert b.dtype == a.dtype.newbyteorder("=") and b.dtype.isnative, name
        np.testing.assert_array_equal(b, a, err_msg=name)
        assert not b.flags.writeable and b.flags.aligned and b.flags.c_contiguous
        with pytest.raises(ValueError):
            b[...] = 0


def test_empty_model_and_numpy_scalars(tmp_path):
    p = tmp_path / "e.fcm"
    write_model_file(p, {}, {})
    assert p.stat().st_size == 96
    assert read_model_file(p)[:2] == ({}, {})
    write_model_file(p, {"x": np.float64(0.5)}, {"s": np.int32(-3)})
    meta, arrays, _ = read_model_file(p)
    assert meta == {"x": 0.5} and arrays["s"].shape == () and arrays["s"] == -3


def test_nan_meta_round_trips(tmp_path):
    p = tmp_path / "n.fcm"
    write_model_file(p, {"nan": float("nan")}, {})
    assert math.isnan(read_model_file(p)[0]["nan"])


def test_layout_matches_spec(tmp_path):
    p = tmp_path / "m.fcm"
    mid = write_model_file(p, {"k": "v"}, {"x": np.arange(3, dtype=np.uint8), "y": np.ones(2, "<f8")})
    data = p.read_bytes()
    assert data[:8] == b"FCMODEL\x00"
    version, hlen = struct.unpack("<HI", data[8:14])
    assert version == 1
    header = msgpack.unpackb(data[14 : 14 + hlen])
    start = -(-(14 + hlen) // 64) * 64
    assert header == {
        "arrays": [entry("x", "<u1", [3], 0, 3), entry("y", "<f8", [2], 64, 16)],
        "meta": {"k": "v"},
    }
    assert data[14 + hlen : start] == bytes(start - 14 - hlen)
    assert data[start : start + 3] == b"\x00\x01\x02"
    assert data[start + 64 : start + 80] == np.ones(2, "<f8").tobytes()
    assert len(data) == start + 80 + 32
    assert data[-32:] == hashlib.sha256(data[:-32]).digest()
    assert mid == data[-32:-16].hex()


def test_forge_helper_makes_valid_files(tmp_path):
    header, payload = good_header_and_payload()
    meta, arrays, _ = read_model_file(put(tmp_path, forge(header, payload)))
    assert meta == {"k": 1} and arrays["b"].tolist() == [1, 2, 3]


# ---------------------------------------------------------------- determinism


def test_deterministic_bytes_and_id(tmp_path):
    arrays = sample_arrays()
    p1, p2 = tmp_path / "1.fcm", tmp_path / "2.fcm"
    id1 = write_model_file(p1, SAMPLE_META, arrays)
    # same content, other insertion orders and other memory layouts
    meta2 = dict(reversed(list(SAMPLE_META.items())))
    meta2["nested"] = dict(reversed(list(SAMPLE_META["nested"].items())))
    arrays2 = {k: np.array(v, order="F") for k, v in reversed(list(arrays.items()))}
    id2 = write_model_file(p2, meta2, arrays2)
    assert id1 == id2
    assert p1.read_bytes() == p2.read_bytes()


@pytest.mark.parametrize(
    "change",
    ["element", "meta_value", "meta_key", "name", "dtype", "shape", "int_vs_float", "extra_array"],
)
def test_different_content_gives_different_id(tmp_path, change):
    meta = {"a": 1, "b": [1, 2]}
    arrays = {"x": np.arange(6, dtype=np.float32)}
    base = write_model_file(tmp_path / "base.fcm", meta, arrays)
    meta2, arrays2 = {**meta}, {**arrays}
    if change == "element":
        x = arrays["x"].copy()
        x[3] = 99
        arrays2["x"] = x
    elif change == "meta_value":
        meta2["b"] = [1, 3]
    elif change == "meta_key":
        meta2 = {"c": 1, "b": [1, 2]}
    elif change == "name":
        arrays2 = {"y": arrays["x"]}
    elif change == "dtype":
        arrays2["x"] = arrays["x"].view(np.int32)  # same bytes, other dtype
    elif change == "shape":
        arrays2["x"] = arrays["x"].reshape(2, 3)  # same bytes, other shape
    elif change == "int_vs_float":
        meta2["a"] = 1.0
    elif change == "extra_array":
        arrays2["z"] = np.zeros(0, np.uint8)
    assert write_model_file(tmp_path / "other.fcm", meta2, arrays2) != base


# ---------------------------------------------------------------- writing safely


def _leftovers(folder):
    return sorted(n for n in os.listdir(folder) if n.endswith(".tmp"))


@pytest.mark.parametrize(
    "meta, arrays, fragment",
    [
        ({}, {"c": np.zeros(3, np.complex128)}, "complex128"),
        ({}, {"b": np.zeros(3, bool)}, "bool"),
        ({}, {"o": np.array([None], dtype=object)}, "object"),
        ({}, {"u": np.zeros(2, np.uint32)}, "uint32"),
        ({}, {"s": np.zeros(2, [("a", "<f4")])}, "'s'"),
        ({}, {"l": [1.0, 2.0]}, "not a numpy.ndarray"),
        ({}, {"": np.zeros(1, np.uint8)}, "non-empty"),
        ({}, {3: np.zeros(1, np.uint8)}, "non-empty str"),
        ({"set": {1, 2}}, {}, "meta['set']"),
        ({"b": b"raw"}, {}, "bytes"),
        ({"np": np.float32(1)}, {}, "float32"),
        ({"arr": np.zeros(2)}, {}, "ndarray"),
        ({"k": {1: "int key"}}, {}, "keys must be str"),
        ({1: "x"}, {}, "keys must be str"),
        ({"huge": 2**64}, {}, "64 bits"),
        ({"tiny": -(2**63) - 1}, {}, "64 bits"),
        ({"deep": nest(32)}, {}, "nested"),
        ("not a dict", {}, "meta must be a dict"),
        ({}, [np.zeros(1)], "arrays must be a dict"),
    ],
)
def test_failed_write_leaves_existing_file_intact(tmp_path, meta, arrays, fragment):
    p = tmp_path / "model.fcm"
    good_id = write_model_file(p, {"good": True}, {"x": np.arange(4, dtype=np.float32)})
    before = p.read_bytes()
    with pytest.raises(ModelFileError) as ei:
        write_model_file(p, meta, arrays)
    assert fragment in str(ei.value) and str(p) in str(ei.value)
    assert p.read_bytes() == before and model_id_of(p) == good_id
    assert _leftovers(tmp_path) == []


def test_failed_write_creates_no_file(tmp_path):
    p = tmp_path / "new.fcm"
    with pytest.raises(ModelFileError):
        write_model_file(p, {}, {"c": np.zeros(1, np.complex128)})
    assert os.listdir(tmp_path) == []


def test_os_failure_during_write_is_clean(tmp_path, monkeypatch):
    p = tmp_path / "model.fcm"
    write_model_file(p, {"v": 1}, {})
    before = p.read_bytes()

    def boom(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(mf.os, "replace", boom)
    with pytest.raises(ModelFileError, match="No space left"):
        write_model_file(p, {"v": 2}, {"x": np.zeros(100)})
    monkeypatch.undo()
    assert p.read_bytes() == before
    assert _leftovers(tmp_path) == []


def test_write_into_missing_folder(tmp_path):
    with pytest.raises(ModelFileError, match="cannot write"):
        write_model_file(tmp_path / "nope" / "m.fcm", {}, {})


def test_overwrite_replaces(tmp_path):
    p = tmp_path / "m.fcm"
    write_model_file(p, {"v": 1}, {})
    write_model_file(p, {"v": 2}, {})
    assert read_model_file(p)[0] == {"v": 2}
    assert _leftovers(tmp_path) == []


# ---------------------------------------------------------------- refusals: the prefix


def test_missing_file(tmp_path):
    refuse(tmp_path / "absent.fcm", "cannot read")


def test_directory(tmp_path):
    with pytest.raises(ModelFileError):
        read_model_file(tmp_path)


@pytest.mark.parametrize("data", [b"", b"FCM", MAGIC, MAGIC + b"\x01\x00\x05"])
def test_too_short(tmp_path, data):
    refuse(put(tmp_path, data), "too short")


@pytest.mark.parametrize(
    "data", [b"PK\x03\x04" + bytes(200), b"\x89PNG\r\n\x1a\n" + bytes(100), b"FCMODEL\x01" + bytes(100), b"x"]
)
def test_wrong_magic(tmp_path, data):
    refuse(put(tmp_path, data), "not a facecast model file")


@pytest.mark.parametrize("version", [0, 2, 65535])
def test_unknown_version(tmp_path, version):
    header, payload = good_header_and_payload()
    msg = refuse(put(tmp_path, forge(header, payload, version=version)), f"version {version}")
    assert "supports version 1" in msg


def test_header_length_beyond_file(tmp_path, small_file):
    data = bytearray(small_file.read_bytes())
    data[10:14] = struct.pack("<I", 0xFFFFFFFF)
    refuse(put(tmp_path, bytes(data)), "header length 4294967295", "beyond")
    data[10:14] = struct.pack("<I", 0)
    refuse(put(tmp_path, bytes(data)), "header length is 0")


# ---------------------------------------------------------------- refusals: the header


@pytest.mark.parametrize(
    "header_bytes, fragment",
    [
        (b"\xc1", "not valid msgpack"),  # never-used byte
        (b"\x92\x01", "not valid msgpack"),  # incomplete array
        (b"\x80\x80", "not valid msgpack"),  # extra data after the object
        (b"\xdb\x7f\xff\xff\xff" + b"x" * 10, "not valid msgpack"),  # str32 claiming 2 GiB
        (b"\xdd\xff\xff\xff\xff", "not valid msgpack"),  # array32 claiming 4 G items
        (b"\xdf\xff\xff\xff\xff", "not valid msgpack"),  # map32 claiming 4 G pairs
        (b"\xa2\xff\xfe", "not valid msgpack"),  # invalid UTF-8
        (b"\x81\x01\x02", "not valid msgpack"),  # int map key
        (b"\x91" * 2000 + b"\x90", "not valid msgpack"),  # too deep for msgpack
        (b"\x90", "header must be a map"),
        (b"\xa3abc", "header must be a map"),
    ],
)
def test_header_not_msgpack(tmp_path, header_bytes, fragment):
    t = time.perf_counter()
    refuse(put(tmp_path, forge(header_bytes=header_bytes)), fragment)
    assert time.perf_counter() - t < 0.5


def _with(header, **changes):
    return {**header, **changes}


def _entry_with(header, i=0, **changes):
    arrays = [dict(e) for e in header["arrays"]]
    arrays[i].update(changes)
    return _with(header, arrays=arrays)


H0, P0 = good_header_and_payload()
ONE = {"arrays": [entry("a", "<f4", [2], 0, 8)], "meta": {}}
ONE_P = bytes(8)

HEADER_CASES = {
    "missing meta": ({"arrays": []}, b"", "exactly the keys"),
    "missing arrays": ({"meta": {}}, b"", "exactly the keys"),
    "extra key": ({"arrays": [], "extra": 1, "meta": {}}, b"", "exactly the keys"),
    "meta not map": ({"arrays": [], "meta": [1]}, b"", "'meta' must be a map"),
    "arrays not list": ({"arrays": {}, "meta": {}}, b"", "'arrays' must be a list"),
    "entry not map": ({"arrays": [1], "meta": {}}, b"", "arrays[0] must be a map"),
    "entry missing key": (
        {"arrays": [{"dtype": "<f4", "name": "a", "offset": 0, "shape": [2]}], "meta": {}},
        ONE_P,
        "missing keys ['nbytes']",
    ),
    "entry extra key": ({"arrays": [{**ONE["arrays"][0], "zz": 0}], "meta": {}}, ONE_P, "unexpected keys"),
    "name not str": (_entry_with(ONE, name=5), ONE_P, "name must be a non-empty str"),
    "name empty": (_entry_with(ONE, name=""), ONE_P, "name must be a non-empty str"),
    "name bin": (_entry_with(ONE, name=b"a"), ONE_P, "name must be a non-empty str"),
    "unknown dtype": (_entry_with(ONE, dtype="<c16"), ONE_P, "unknown dtype '<c16'"),
    "big-endian dtype": (_entry_with(ONE, dtype=">f4"), ONE_P, "unknown dtype"),
    "dtype not str": (_entry_with(ONE, dtype=4), ONE_P, "unknown dtype 4"),
    "shape not list": (_entry_with(ONE, shape=2), ONE_P, "shape must be a list"),
    "negative shape": (_entry_with(ONE, shape=[-2]), ONE_P, "non-negative ints"),
    "float shape": (_entry_with(ONE, shape=[2.0]), ONE_P, "non-negative ints"),
    "bool shape": (_entry_with(ONE, shape=[True, 2]), ONE_P, "non-negative ints"),
    "str shape": (_entry_with(ONE, shape=["2"]), ONE_P, "non-negative ints"),
    "too many dims": (_entry_with(ONE, shape=[1] * 33), ONE_P, "33 dimensions"),
    "nbytes mismatch": (_entry_with(ONE, nbytes=4), ONE_P, "nbytes 4 does not match"),
    "nbytes negative": (_entry_with(ONE, nbytes=-8), ONE_P, "nbytes must be a non-negative int"),
    "offset not int": (_entry_with(ONE, offset="0"), ONE_P, "offset must be a non-negative int"),
    "offset bool": (_entry_with(ONE, offset=False), ONE_P, "offset must be a non-negative int"),
    "offset unaligned": (_entry_with(ONE, offset=8), bytes(16), "not a multiple of 64"),
    "offset beyond end": (_entry_with(ONE, offset=64), ONE_P, "runs beyond the end of the payload"),
    "offset far beyond end": (_entry_with(ONE, offset=2**62), ONE_P, "runs beyond"),
    "gap": (_entry_with(ONE, offset=64), bytes(72), "leaves a gap"),
    "overlap": (_entry_with(H0, 1, offset=0, shape=[3], nbytes=3), P0[:27], "overlaps"),
    "duplicate name": (_entry_with(H0, 1, name="a"), P0, "duplicated or out of order"),
    "out of order": (
        {"arrays": [H0["arrays"][1] | {"offset": 0}, H0["arrays"][0] | {"offset": 64}], "meta": {}},
        b"\x01\x02\x03" + bytes(61) + bytes(24),
        "out of order",
    ),
    "trailing garbage": (ONE, ONE_P + b"junk", "trailing garbage"),
    "padding after array garbage": (ONE, ONE_P + bytes(60), "trailing garbage"),
    "meta bin value": ({"arrays": [], "meta": {"b": b"x"}}, b"", "bytes"),
    "meta ext value": ({"arrays": [], "meta": {"e": msgpack.ExtType(5, b"x")}}, b"", "ExtType"),
    "meta bin key": ({"arrays": [], "meta": {b"k": 1}}, b"", "non-str key"),
    "meta too deep": ({"arrays": [], "meta": {"d": nest(32)}}, b"", "nested deeper"),
}


@pytest.mark.parametrize("case", list(HEADER_CASES))
def test_forged_header_rejected(tmp_path, case):
    header, payload, fragment = HEADER_CASES[case]
    refuse(put(tmp_path, forge(header, payload)), fragment)


@pytest.mark.parametrize(
    "shape, nbytes",
    [([2**40], 2**42), ([2**40], 8), ([2**62, 2**62, 2**62], 8), ([2**31] * 32, 2**63)],
)
def test_huge_shape_rejected_fast_without_allocating(tmp_path, shape, nbytes):
    p = put(tmp_path, forge(_entry_with(ONE, shape=shape, nbytes=nbytes), ONE_P))
    t = time.perf_counter()
    with pytest.raises(ModelFileError):
        read_model_file(p)
    assert time.perf_counter() - t < 0.2


def test_header_not_canonical(tmp_path):
    unsorted = {"arrays": [], "meta": {"b": 1, "a": 2}}
    refuse(put(tmp_path, forge(unsorted)), "canonical")
    entry_unsorted = {"arrays": [{"name": "a", "dtype": "<f4", "shape": [2], "offset": 0, "nbytes": 8}], "meta": {}}
    refuse(put(tmp_path, forge(entry_unsorted, ONE_P)), "canonical")
    single_float = msgpack.packb({"arrays": [], "meta": {"x": 0.5}}, use_single_float=True)
    refuse(put(tmp_path, forge(header_bytes=single_float)), "canonical")
    # an int in a wider encoding than needed: {"arrays": [], "meta": {"n": uint16 1}}
    wide_int = b"\x82\xa6arrays\x90\xa4meta\x81\xa1n\xcd\x00\x01"
    refuse(put(tmp_path, forge(header_bytes=wide_int)), "canonical")
    # the same key twice: msgpack keeps the last, the canonical form has one
    dup = b"\x82\xa6arrays\x90\xa4meta\x82\xa1n\x01\xa1n\x02"
    refuse(put(tmp_path, forge(header_bytes=dup)), "canonical")


def test_nonzero_padding(tmp_path):
    hb = msgpack.packb(ONE, use_bin_type=True)
    pad = (-(14 + len(hb))) % 64
    assert pad > 0
    refuse(put(tmp_path, forge(ONE, ONE_P, padding=b"\x01" + bytes(pad - 1))), "nonzero padding")
    header, payload = good_header_and_payload()
    payload = payload[:24] + b"\x07" + payload[25:]
    refuse(put(tmp_path, forge(header, payload)), "nonzero padding before array 'b'")


# ---------------------------------------------------------------- refusals: damage


def test_every_truncation_is_refused(tmp_path, small_file):
    data = small_file.read_bytes()
    hlen = struct.unpack("<I", data[10:14])[0]
    assert len(data) > 14 + hlen + 64 + 32  # header, payload and trailer all present
    p = tmp_path / "cut.fcm"
    for n in range(len(data)):  # every cut: prefix, header, padding, payload, trailer
        p.write_bytes(data[:n])
        with pytest.raises(ModelFileError):
            read_model_file(p)


def test_every_single_byte_flip_is_refused(tmp_path, small_file):
    data = small_file.read_bytes()
    hlen = struct.unpack("<I", data[10:14])[0]
    p = tmp_path / "flip.fcm"
    for i in range(len(data)):
        for mask in (0x01, 0x80) if i % 5 == 0 else (0x01,):
            bad = bytearray(data)
            bad[i] ^= mask
            p.write_bytes(bytes(bad))
            with pytest.raises(ModelFileError) as ei:
                read_model_file(p)
            if i >= 14 + hlen:  # padding, payload, trailer: only the hash can tell
                assert "corrupt: content hash mismatch" in str(ei.value)


def test_appended_bytes_are_refused(tmp_path, small_file):
    data = small_file.read_bytes()
    refuse(put(tmp_path, data + b"\x00"), "trailing garbage")
    refuse(put(tmp_path, data + data), "trailing garbage")


# ---------------------------------------------------------------- expect


def test_expect(tmp_path):
    p = tmp_path / "m.fcm"
    write_model_file(p, {}, {"mean": np.zeros((4, 2), np.float32), "tri": np.zeros((3, 3), np.int32)})
    read_model_file(p, expect={"mean": ("<f4", 2), "tri": (np.int32, 2)})
    read_model_file(p, expect={"mean": ("float32", None)})
    refuse(p, "'basis'", "missing", expect={"basis": ("<f4", 2)})
    refuse(p, "'mean'", "dtype <f4, expected <f8", expect={"mean": ("<f8", 2)})
    refuse(p, "'tri'", "ndim 2, expected 1", expect={"tri": ("<i4", 1)})


@pytest.mark.parametrize("bad", [{"x": "<f4"}, {"x": ("nonsense", 1)}, {"x": ("<c16", 1)}, {"x": ("<f4", -1)}])
def test_bad_expect_is_a_caller_error(small_file, bad):
    with pytest.raises((TypeError, ValueError)) as ei:
        read_model_file(small_file, expect=bad)
    assert not isinstance(ei.value, ModelFileError)


# ---------------------------------------------------------------- fuzzing


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz") / "f.fcm"


@pytest.fixture(scope="module")
def valid_bytes(tmp_path_factory):
    p = tmp_path_factory.mktemp("valid") / "v.fcm"
    write_model_file(
        p,
        {"a": [1, 2.5, "x"], "b": {"c": None}},
        {"m": np.arange(10, dtype=np.float32), "n": np.arange(3, dtype=np.uint8), "z": np.zeros(())},
    )
    return p.read_bytes()


def _read_or_model_error(path):
    """Reading must either succeed or raise ModelFileError: never anything else."""
    try:
        return read_model_file(path)
    except ModelFileError:
        return None


FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FORGED = settings(FUZZ, max_examples=100)  # generating structured headers costs more


@FUZZ
@given(data=st.binary(max_size=600), magic_prefix=st.booleans())
def test_random_bytes_are_refused(scratch, data, magic_prefix):
    if magic_prefix:
        data = MAGIC + b"\x01\x00" + data
    scratch.write_bytes(data)
    with pytest.raises(ModelFileError):
        read_model_file(scratch)


@st.composite
def mutations(draw, data: bytes):
    out = bytearray(data)
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["flip", "set", "insert", "delete", "truncate", "append", "splice"]))
        i = draw(st.integers(0, max(len(out) - 1, 0)))
        if kind == "flip" and out:
            out[i] ^= 1 << draw(st.integers(0, 7))
        elif kind == "set" and out:
            out[i] = draw(st.integers(0, 255))
        elif kind == "insert":
            out[i:i] = draw(st.binary(min_size=1, max_size=16))
        elif kind == "delete":
            del out[i : i + draw(st.integers(1, 16))]
        elif kind == "truncate":
            del out[i:]
        elif kind == "append":
            out += draw(st.binary(min_size=1, max_size=16))
        elif kind == "splice":
            j = draw(st.integers(0, max(len(out) - 1, 0)))
            n = draw(st.integers(1, 16))
            out[i : i + n] = out[j : j + n]
    return bytes(out)


@FUZZ
@given(st.data())
def test_mutated_files_are_refused(scratch, valid_bytes, data):
    bad = data.draw(mutations(valid_bytes))
    assume(bad != valid_bytes)
    scratch.write_bytes(bad)
    with pytest.raises(ModelFileError):
        read_model_file(scratch)


@FORGED
@given(st.data())
def test_mutated_headers_rehashed_fail_cleanly(scratch, valid_bytes, data):
    """Damage the header, then seal it with a correct hash: the structural checks alone decide."""
    hlen = struct.unpack("<I", valid_bytes[10:14])[0]
    start = -(-(14 + hlen) // 64) * 64
    header = data.draw(mutations(valid_bytes[14 : 14 + hlen]))
    assume(header)
    payload = valid_bytes[start:-32]
    scratch.write_bytes(forge(header_bytes=header, payload=payload))
    _read_or_model_error(scratch)


msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats(allow_nan=False)
    | st.text(max_size=8)
    | st.binary(max_size=8),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=6), kids, max_size=4),
    max_leaves=20,
)
entries = st.fixed_dictionaries(
    {
        "dtype": st.sampled_from(ALL_DTYPES + ["<c8", "f4", ""]) | msgpack_values,
        "name": st.sampled_from(["a", "b", ""]) | msgpack_values,
        "nbytes": st.integers(-1, 2**64 - 1) | st.sampled_from([0, 1, 4, 8, 24]) | msgpack_values,
        "offset": st.sampled_from([0, 64, 128, 1, 2**40]) | msgpack_values,
        "shape": st.lists(st.integers(-1, 2**40) | st.sampled_from([0, 1, 2, 3]), max_size=4) | msgpack_values,
    }
)
headers = st.fixed_dictionaries({"arrays": st.lists(entries, max_size=3), "meta": msgpack_values}) | msgpack_values


@FORGED
@given(header=headers, payload=st.binary(max_size=200))
def test_random_headers_rehashed_fail_cleanly(scratch, header, payload):
    scratch.write_bytes(forge(header, payload))
    result = _read_or_model_error(scratch)
    if result is not None:  # accepted: then it must be what a writer would write
        meta, arrays, mid = result
        again = scratch.with_name("again.fcm")
        assert write_model_file(again, meta, dict(arrays)) == mid
