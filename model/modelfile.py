"""The facecast model file: named numpy arrays plus a metadata dict, sealed by a SHA-256.

This module is the reference reader and writer of the container that spec/model.md
specifies. The header is msgpack and the arrays are raw little-endian bytes, so
reading a model from a stranger runs no code (no pickle anywhere). The first 16
bytes of the trailing SHA-256 are the model id that bitstreams name.

The writer is deterministic: the same meta and arrays always give the same bytes,
hence the same id. The reader accepts only what the writer would have written,
byte for byte, so that a model id names exactly one content.
"""

from __future__ import annotations

import hashlib
import os
import struct
from collections.abc import Mapping
from typing import Any

import msgpack
import numpy as np

from facecast.errors import ModelFileError
from facecast.files import atomic_write, open_regular

__all__ = [
    "MAGIC",
    "VERSION",
    "SUPPORTED_VERSIONS",
    "DTYPES",
    "write_model_file",
    "read_model_file",
    "model_id_of",
    "MAX_MODEL_BYTES",
    "MAX_MODEL_FILE_BYTES",
    "MAX_HEADER_BYTES",
    "MAX_HEADER_ITEMS",
    "MAX_HEADER_DEPTH",
]

MAGIC = b"FCMODEL\x00"
VERSION = 1
SUPPORTED_VERSIONS = (1,)

# The dtype codes a model file may hold, as stored in the header (always little-endian).
DTYPES = ("<f2", "<f4", "<f8", "<i4", "<i8", "<u1", "<u2")

_PREFIX = struct.Struct("<8sHI")  # magic, format version, header length: 14 bytes
_ALIGN = 64  # payload start and every array offset are multiples of this
_TRAILER = 32  # SHA-256 of everything before it
_ID_BYTES = 16  # the model id is this many leading bytes of the trailer, as hex
_MAX_DEPTH = 32  # nesting of lists/dicts in meta (the top-level dict counts as 1)
_MAX_NDIM = 32
_INT_MIN, _INT_MAX = -(2**63), 2**64 - 1  # what msgpack can carry
_ENTRY_KEYS = ("dtype", "name", "nbytes", "offset", "shape")  # sorted, as written
_HEADER_KEYS = ("arrays", "meta")  # sorted, as written

# This reader's limits (spec/model.md, "Limits"): a file beyond one is refused before the
# reader reads, decodes or allocates by it, whatever its hash says.
MAX_MODEL_BYTES = 128 * 2**20  # a model from the network (a codec model is ~3.3 MB, a full GRID model 43 MB)
# A model file named on the command line: the user chose it, and a 99 % model of a whole
# talker is a few hundred MB; the header, dimension and reference limits still apply.
MAX_MODEL_FILE_BYTES = 4 * 2**30
MAX_HEADER_BYTES = 2**20  # hlen (a GRID model's header is ~2 KB; 1,000 clip names ~15 KB)
MAX_HEADER_ITEMS = 100_000  # msgpack objects in the header, every map key and value counted
MAX_HEADER_DEPTH = 64  # nesting of maps and arrays, the header map at depth 1 (meta's own rule is 32)

_NP_DTYPE = {code: np.dtype(code) for code in DTYPES}
_CODE_OF = {(dt.kind, dt.itemsize): code for code, dt in _NP_DTYPE.items()}
_MIN_FILE = _ALIGN + _TRAILER  # prefix + smallest header, padded, then the trailer


def _align(n: int) -> int:
    return -(-n // _ALIGN) * _ALIGN


def _where(path: Any) -> str:
    try:
        return os.fspath(path) if not isinstance(path, bytes) else os.fsdecode(path)
    except TypeError:
        return repr(path)


def _pack(obj: Any) -> bytes:
    # use_bin_type keeps str and bytes apart; floats are always float64 (0xcb).
    return msgpack.packb(obj, use_bin_type=True, use_single_float=False, strict_types=False)


def _code_of(dt: np.dtype) -> str | None:
    """The stored code for a numpy dtype of any byte order, or None if not storable."""
    if dt.fields is not None or dt.subdtype is not None:
        return None
    return _CODE_OF.get((dt.kind, dt.itemsize))


# ---------------------------------------------------------------- meta


def _canonical_meta(value: Any, at: str, depth: int, where: str) -> Any:
    """Validate one meta value for writing and return it in canonical form.

    Dicts come back with their keys sorted (recursively), tuples as lists, and
    subclasses of int/float/str as the plain builtins, so the msgpack bytes
    depend only on the value.
    """
    if value is None or isinstance(value, bool):
        return value
    if isinstance(value, int):
        if not _INT_MIN <= value <= _INT_MAX:
            raise ModelFileError(f"{where}: {at} = {value} does not fit in 64 bits")
        return int(value)
    if isinstance(value, float):
        return float(value)
    if isinstance(value, str):
        return str(value)
    if isinstance(value, (list, tuple, dict)):
        if depth >= _MAX_DEPTH:
            raise ModelFileError(f"{where}: {at} is nested deeper than {_MAX_DEPTH} levels")
        if isinstance(value, dict):
            for key in value:
                if not isinstance(key, str):
                    raise ModelFileError(
                        f"{where}: {at} has a key {key!r} of type {type(key).__name__}; keys must be str"
                    )
            return {
                str(k): _canonical_meta(value[k], f"{at}[{k!r}]", depth + 1, where)
                for k in sorted(value)
            }
        return [_canonical_meta(v, f"{at}[{i}]", depth + 1, where) for i, v in enumerate(value)]
    raise ModelFileError(
        f"{where}: {at} has unsupported type {type(value).__module__}.{type(value).__qualname__} "
        "(meta holds only str, int, float, bool, None, list and dict)"
    )


def _check_meta(value: Any, at: str, depth: int, where: str) -> None:
    """Check that a decoded meta value holds only the types a writer may write."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return
    if isinstance(value, (list, dict)):
        if depth >= _MAX_DEPTH:
            raise ModelFileError(f"{where}: header {at} is nested deeper than {_MAX_DEPTH} levels")
        if isinstance(value, dict):
            for k, v in value.items():
                if not isinstance(k, str):
                    raise ModelFileError(f"{where}: header {at} has a non-str key {k!r}")
                _check_meta(v, f"{at}[{k!r}]", depth + 1, where)
        else:
            for i, v in enumerate(value):
                _check_meta(v, f"{at}[{i}]", depth + 1, where)
        return
    raise ModelFileError(f"{where}: header {at} holds a {type(value).__name__}, which meta may not hold")


# ---------------------------------------------------------------- writing


def _serialise(meta: Any, arrays: Any, where: str) -> list[bytes]:
    """Every byte of the file before the trailer, as a list of chunks."""
    if not isinstance(meta, Mapping):
        raise ModelFileError(f"{where}: meta must be a dict, not {type(meta).__name__}")
    if not isinstance(arrays, Mapping):
        raise ModelFileError(f"{where}: arrays must be a dict, not {type(arrays).__name__}")
    canon_meta = _canonical_meta(dict(meta), "meta", 0, where)

    for name in arrays:
        if not isinstance(name, str) or not name:
            raise ModelFileError(f"{where}: array name {name!r} must be a non-empty str")
    entries, blobs = [], []
    cursor = 0
    for name in sorted(arrays):
        arr = arrays[name]
        if isinstance(arr, np.generic):  # a numpy scalar is stored as a 0-d array
            arr = np.asarray(arr)
        if not isinstance(arr, np.ndarray):
            raise ModelFileError(
                f"{where}: array {name!r} is a {type(arr).__name__}, not a numpy.ndarray"
            )
        code = _code_of(arr.dtype)
        if code is None:
            raise ModelFileError(
                f"{where}: array {name!r} has dtype {arr.dtype}, which a model file cannot hold "
                f"(supported: {', '.join(DTYPES)})"
            )
        if arr.ndim > _MAX_NDIM:
            raise ModelFileError(f"{where}: array {name!r} has {arr.ndim} dimensions (at most {_MAX_NDIM})")
        blob = arr.astype(_NP_DTYPE[code], copy=False).tobytes(order="C")
        offset = _align(cursor)
        entries.append(
            {"dtype": code, "name": name, "nbytes": len(blob), "offset": offset, "shape": list(arr.shape)}
        )
        blobs.append((offset - cursor, blob))
        cursor = offset + len(blob)

    try:
        header = _pack({"arrays": entries, "meta": canon_meta})
    except (TypeError, ValueError, OverflowError) as e:  # pragma: no cover - guarded above
        raise ModelFileError(f"{where}: meta cannot be serialised: {e}") from e
    if len(header) > 0xFFFFFFFF:
        raise ModelFileError(f"{where}: header is {len(header)} bytes, more than a uint32 can count")

    start = _PREFIX.size + len(header)
    chunks = [_PREFIX.pack(MAGIC, VERSION, len(header)), header, bytes(_align(start) - start)]
    for gap, blob in blobs:
        chunks.append(bytes(gap))
        chunks.append(blob)
    return chunks


def write_model_file(path: str | os.PathLike, meta: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> str:
    """Write ``meta`` and ``arrays`` to ``path`` atomically and return the model id.

    The file is written to a temporary file in the same folder and moved over
    ``path`` only once complete, so a failure never leaves a partial file nor
    harms a file already at ``path``. Any failure raises ModelFileError.
    Tuples in meta are stored (and read back) as lists.
    """
    where = _where(path)
    chunks = _serialise(meta, arrays, where)  # every check happens before the disk is touched
    h = hashlib.sha256()
    for c in chunks:
        h.update(c)
    digest = h.digest()

    try:
        with atomic_write(path, "wb", mode=0o644, durable=True, suffix=".tmp") as f:
            for c in chunks:
                f.write(c)
            f.write(digest)
    except OSError as e:
        raise ModelFileError(f"{where}: cannot write model file: {e.strerror or e}") from e
    return digest[:_ID_BYTES].hex()


# ---------------------------------------------------------------- reading


def _check_prefix(prefix: bytes, size: int, where: str) -> tuple[int, int]:
    """Check magic, version and header length against the file size; return (H, payload start)."""
    if not MAGIC.startswith(prefix[: len(MAGIC)]):
        raise ModelFileError(
            f"{where}: not a facecast model file (starts {prefix[:len(MAGIC)]!r}, expected {MAGIC!r})"
        )
    if size < _PREFIX.size:
        raise ModelFileError(f"{where}: too short ({size} bytes) to be a model file (at least {_MIN_FILE})")
    _, version, hlen = _PREFIX.unpack(prefix[: _PREFIX.size])
    if version not in SUPPORTED_VERSIONS:
        raise ModelFileError(
            f"{where}: model file format version {version} is not supported "
            f"(this reader supports version {', '.join(map(str, SUPPORTED_VERSIONS))})"
        )
    if hlen == 0:
        raise ModelFileError(f"{where}: header length is 0")
    if _PREFIX.size + hlen + _TRAILER > size:
        raise ModelFileError(
            f"{where}: header length {hlen} runs beyond the end of the file ({size} bytes): truncated?"
        )
    start = _align(_PREFIX.size + hlen)
    if start + _TRAILER > size:
        raise ModelFileError(f"{where}: truncated: {size} bytes, but the payload starts at byte {start}")
    if hlen > MAX_HEADER_BYTES:
        raise ModelFileError(f"{where}: header length {hlen:,} bytes exceeds this reader's limit "
                             f"(MAX_HEADER_BYTES = {MAX_HEADER_BYTES:,})")
    return hlen, start


# msgpack type bytes -> bytes that follow, for the objects of fixed size (nil, bools,
# numbers, fixext), and -> (width of the length field, bytes after it besides the
# data) for those with a length (bin, str, ext).
_FIXED_SIZE = {0xC0: 0, 0xC2: 0, 0xC3: 0, 0xCA: 4, 0xCB: 8, 0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8,
               0xD0: 1, 0xD1: 2, 0xD2: 4, 0xD3: 8, 0xD4: 2, 0xD5: 3, 0xD6: 5, 0xD7: 9, 0xD8: 17}
_SIZED = {0xC4: (1, 0), 0xC5: (2, 0), 0xC6: (4, 0), 0xC7: (1, 1), 0xC8: (2, 1), 0xC9: (4, 1),
          0xD9: (1, 0), 0xDA: (2, 0), 0xDB: (4, 0)}
_CONTAINER = {0xDC: (2, 1), 0xDD: (4, 1), 0xDE: (2, 2), 0xDF: (4, 2)}  # (count width, children per count)


def _check_header_limits(buf: memoryview, where: str) -> None:
    """Refuse a header holding more than MAX_HEADER_ITEMS msgpack objects, or nested
    deeper than MAX_HEADER_DEPTH, by walking its type bytes without decoding anything.

    The walk costs at most MAX_HEADER_ITEMS steps (a string or number is skipped in one),
    whatever the header holds. Malformed bytes end the walk quietly: the msgpack decoder
    that runs next refuses them with its own message."""
    n = len(buf)
    pos, items, depth = 0, 0, 0
    remaining, stack = 1, []       # objects still to read in the open container, and above it
    while True:
        if remaining == 0:
            if not stack:
                return
            remaining = stack.pop()
            depth -= 1
            continue
        if pos >= n:
            return
        b = buf[pos]
        pos += 1
        remaining -= 1
        items += 1
        if items > MAX_HEADER_ITEMS:
            raise ModelFileError(f"{where}: header holds more than {MAX_HEADER_ITEMS:,} msgpack "
                                 f"objects: exceeds this reader's limit (MAX_HEADER_ITEMS)")
        if b <= 0x7F or b >= 0xE0:
            continue
        if 0xA0 <= b <= 0xBF:
            pos += b & 0x1F
            continue
        if b in _FIXED_SIZE:
            pos += _FIXED_SIZE[b]
            continue
        if b in _SIZED:
            width, extra = _SIZED[b]
            if pos + width > n:
                return
            pos += width + extra + int.from_bytes(buf[pos:pos + width], "big")
            continue
        if b <= 0x9F:                      # fixmap 0x80-0x8f, fixarray 0x90-0x9f
            count = (b & 0x0F) * (2 if b <= 0x8F else 1)
        elif b in _CONTAINER:
            width, per = _CONTAINER[b]
            if pos + width > n:
                return
            count = per * int.from_bytes(buf[pos:pos + width], "big")
            pos += width
        else:                              # 0xc1: never used; the decoder refuses it
            return
        if depth + 1 > MAX_HEADER_DEPTH:  # the header map itself is depth 1
            raise ModelFileError(f"{where}: header is not valid msgpack for this reader: nested "
                                 f"deeper than {MAX_HEADER_DEPTH} levels, which exceeds this "
                                 "reader's limit (MAX_HEADER_DEPTH)")
        if count > n - pos:                # more objects than bytes left: malformed (R8)
            return
        if count > MAX_HEADER_ITEMS:
            raise ModelFileError(f"{where}: header holds a container of {count:,} objects: "
                                 f"exceeds this reader's limit (MAX_HEADER_ITEMS = {MAX_HEADER_ITEMS:,})")
        if count:
            stack.append(remaining)
            remaining = count
            depth += 1


def _int_field(entry: dict, key: str, label: str, where: str) -> int:
    v = entry[key]
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        raise ModelFileError(f"{where}: {label} {key} must be a non-negative int, not {v!r}")
    return v


def _check_entries(raw: Any, available: int, where: str) -> list[tuple[str, str, tuple, int, int]]:
    """Validate the header's array list against the payload size, without allocating."""
    if not isinstance(raw, list):
        raise ModelFileError(f"{where}: header 'arrays' must be a list, not {type(raw).__name__}")
    out = []
    cursor = 0
    prev = None
    for i, entry in enumerate(raw):
        label = f"header arrays[{i}]"
        if not isinstance(entry, dict):
            raise ModelFileError(f"{where}: {label} must be a map, not {type(entry).__name__}")
        keys = set(entry)
        if keys != set(_ENTRY_KEYS):
            missing = sorted(set(_ENTRY_KEYS) - keys)
            extra = sorted(map(repr, keys - set(_ENTRY_KEYS)))
            raise ModelFileError(
                f"{where}: {label} has missing keys {missing} / unexpected keys [{', '.join(extra)}]"
            )
        name = entry["name"]
        if not isinstance(name, str) or not name:
            raise ModelFileError(f"{where}: {label} name must be a non-empty str, not {name!r}")
        label = f"array {name!r}"
        if prev is not None and name <= prev:
            raise ModelFileError(
                f"{where}: {label} is duplicated or out of order (arrays are listed in name order)"
            )
        prev = name
        code = entry["dtype"]
        if not isinstance(code, str) or code not in _NP_DTYPE:
            raise ModelFileError(f"{where}: {label} has unknown dtype {code!r} (known: {', '.join(DTYPES)})")
        shape = entry["shape"]
        if not isinstance(shape, list):
            raise ModelFileError(f"{where}: {label} shape must be a list, not {type(shape).__name__}")
        if len(shape) > _MAX_NDIM:
            raise ModelFileError(f"{where}: {label} has {len(shape)} dimensions (at most {_MAX_NDIM})")
        count = 1
        for n in shape:
            if isinstance(n, bool) or not isinstance(n, int) or n < 0:
                raise ModelFileError(f"{where}: {label} shape {shape!r} must hold non-negative ints")
            count *= n  # Python ints: no overflow, and nothing is allocated
        offset = _int_field(entry, "offset", label, where)
        nbytes = _int_field(entry, "nbytes", label, where)
        want = count * _NP_DTYPE[code].itemsize
        if nbytes != want:
            raise ModelFileError(
                f"{where}: {label} nbytes {nbytes} does not match shape {shape} of {code} ({want} bytes)"
            )
        if offset % _ALIGN:
            raise ModelFileError(f"{where}: {label} offset {offset} is not a multiple of {_ALIGN}")
        if offset < cursor:
            raise ModelFileError(f"{where}: {label} at offset {offset} overlaps the array before it")
        if offset + nbytes > available:
            raise ModelFileError(
                f"{where}: {label} (payload bytes {offset}..{offset + nbytes}) runs beyond the end "
                f"of the payload ({available} bytes): truncated?"
            )
        if offset != _align(cursor):
            raise ModelFileError(
                f"{where}: {label} offset {offset} leaves a gap (expected {_align(cursor)})"
            )
        out.append((name, code, tuple(shape), offset, nbytes))
        cursor = offset + nbytes
    if cursor != available:
        raise ModelFileError(
            f"{where}: trailing garbage: the file is {available - cursor} bytes longer "
            "than its header describes"
        )
    return out


def _parse(data: bytes, where: str) -> tuple[dict, dict[str, np.ndarray], str]:
    """Check every byte of a model file held in memory and decode it."""
    size = len(data)
    hlen, start = _check_prefix(data[: _PREFIX.size], size, where)
    view = memoryview(data)
    _check_header_limits(view[_PREFIX.size : _PREFIX.size + hlen], where)
    items = min(hlen, MAX_HEADER_ITEMS)
    try:
        header = msgpack.unpackb(
            view[_PREFIX.size : _PREFIX.size + hlen],
            raw=False,
            strict_map_key=True,
            use_list=True,
            max_str_len=hlen,
            max_bin_len=hlen,
            max_array_len=items,
            max_map_len=items,
            max_ext_len=hlen,
        )
    except Exception as e:  # msgpack raises several types (and UnicodeDecodeError); all mean the same
        raise ModelFileError(f"{where}: header is not valid msgpack ({type(e).__name__}: {e})") from e
    if not isinstance(header, dict):
        raise ModelFileError(f"{where}: header must be a map, not {type(header).__name__}")
    if set(header) != set(_HEADER_KEYS):
        raise ModelFileError(
            f"{where}: header must have exactly the keys {list(_HEADER_KEYS)}, "
            f"has {sorted(map(repr, header))}"
        )
    meta = header["meta"]
    if not isinstance(meta, dict):
        raise ModelFileError(f"{where}: header 'meta' must be a map, not {type(meta).__name__}")
    _check_meta(meta, "meta", 0, where)
    entries = _check_entries(header["arrays"], size - _TRAILER - start, where)

    digest = hashlib.sha256(view[: size - _TRAILER]).digest()
    if digest != data[size - _TRAILER :]:
        raise ModelFileError(f"{where}: corrupt: content hash mismatch")

    # The hash holds, so what follows can fail only for a file from a faulty writer.
    if any(data[_PREFIX.size + hlen : start]):
        raise ModelFileError(f"{where}: nonzero padding between header and payload")
    cursor = 0
    for name, _, _, offset, nbytes in entries:
        if any(data[start + cursor : start + offset]):
            raise ModelFileError(f"{where}: nonzero padding before array {name!r}")
        cursor = offset + nbytes
    canonical = {
        "arrays": _canonical_meta(header["arrays"], "arrays", 0, where),
        "meta": _canonical_meta(meta, "meta", 0, where),
    }
    if _pack(canonical) != data[_PREFIX.size : _PREFIX.size + hlen]:
        raise ModelFileError(
            f"{where}: header is not in canonical form (keys sorted, smallest int encodings, "
            "float64 floats, str not bin)"
        )

    arrays = {}
    for name, code, shape, offset, nbytes in entries:
        dt = _NP_DTYPE[code]
        arr = np.frombuffer(data, dtype=dt, count=nbytes // dt.itemsize, offset=start + offset)
        arr = arr.reshape(shape)
        if not dt.isnative:  # big-endian host
            arr = arr.astype(dt.newbyteorder("="))
        arr.flags.writeable = False
        arrays[name] = arr
    return meta, arrays, digest[:_ID_BYTES].hex()


def _check_expect(expect: Mapping[str, tuple[Any, int | None]] | None) -> dict[str, tuple[str, int | None]]:
    if expect is None:
        return {}
    if not isinstance(expect, Mapping):
        raise TypeError(f"expect must be a mapping name -> (dtype, ndim), not {type(expect).__name__}")
    out = {}
    for name, spec in expect.items():
        try:
            dtype, ndim = spec
            code = _code_of(np.dtype(dtype))
        except (TypeError, ValueError) as e:
            raise TypeError(f"expect[{name!r}] must be (dtype, ndim), not {spec!r}") from e
        if code is None:
            raise ValueError(f"expect[{name!r}]: dtype {dtype!r} is not one a model file holds ({', '.join(DTYPES)})")
        if ndim is not None and (isinstance(ndim, bool) or not isinstance(ndim, int) or ndim < 0):
            raise ValueError(f"expect[{name!r}]: ndim must be a non-negative int or None, not {ndim!r}")
        out[name] = (code, ndim)
    return out


def read_model_file(
    path: str | os.PathLike, expect: Mapping[str, tuple[Any, int | None]] | None = None,
    max_bytes: int | None = None,
) -> tuple[dict, dict[str, np.ndarray], str]:
    """Read and fully verify a model file; return ``(meta, arrays, model_id)``.

    The arrays are read-only, native-endian views of one bytes object holding the file.
    ``expect`` maps array names to ``(dtype, ndim)`` that the caller requires (``ndim``
    None for any); a missing array or a different dtype or ndim raises ModelFileError.
    A file larger than ``max_bytes`` (default MAX_MODEL_FILE_BYTES) is refused before it is
    read. Every defect of the file raises ModelFileError, whose message names the file.
    """
    where = _where(path)
    required = _check_expect(expect)
    limit = MAX_MODEL_FILE_BYTES if max_bytes is None else max_bytes
    limit_name = "MAX_MODEL_FILE_BYTES" if max_bytes is None else \
        "MAX_MODEL_BYTES" if max_bytes == MAX_MODEL_BYTES else "max_bytes"
    try:
        # Opened without blocking: a FIFO would wait for a writer for ever.
        f, size = open_regular(path)
        with f:
            # Look at the first bytes before reading a file that may not be ours at all.
            _check_prefix(f.read(_PREFIX.size), size, where)
            if size > limit:
                raise ModelFileError(f"{where}: model file is {size:,} bytes, which exceeds this "
                                     f"reader's limit ({limit_name} = {limit:,})")
            f.seek(0)
            data = f.read(size)  # the file's own size, not a length read from it
            if len(data) != size or f.read(1):
                raise ModelFileError(f"{where}: the file changed while it was being read")
    except OSError as e:
        raise ModelFileError(f"{where}: cannot read model file: {e.strerror or e}") from e
    meta, arrays, model_id = _parse(data, where)
    check_arrays(arrays, required, where)
    return meta, arrays, model_id


def check_arrays(arrays: Mapping[str, np.ndarray], expect: Mapping[str, tuple[Any, int | None]],
                 where: str) -> None:
    """Raise ModelFileError naming ``where`` unless every array ``expect`` names is present
    with its dtype and ndim (``ndim`` None for any)."""
    for name, (code, ndim) in _check_expect(expect).items():
        arr = arrays.get(name)
        if arr is None:
            raise ModelFileError(f"{where}: array {name!r} is missing (required: {code}, ndim {ndim})")
        have = _code_of(arr.dtype)
        if have != code:
            raise ModelFileError(f"{where}: array {name!r} has dtype {have}, expected {code}")
        if ndim is not None and arr.ndim != ndim:
            raise ModelFileError(f"{where}: array {name!r} has ndim {arr.ndim}, expected {ndim}")


def model_id_of(path: str | os.PathLike) -> str:
    """The model id of a model file (32 hex digits), after verifying the whole file."""
    return read_model_file(path)[2]

