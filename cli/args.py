"""The argument types and the printer every ``facecast`` command shares.

Each type is an argparse ``type=``: it checks one argument, normalises it and
returns it, or raises ``argparse.ArgumentTypeError`` naming what it expected, so
argparse's one-line error names the option.
"""

from __future__ import annotations

import argparse
import json
import math

from facecast.errors import FacecastError


class UsageError(FacecastError, ValueError):
    """Arguments that do not go together (each alone is well formed)."""


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive whole number, got {text!r}")
    return value


def zmq_endpoint(text: str) -> str:
    """A ZeroMQ endpoint. libzmq takes the port of ``tcp://HOST:PORT`` modulo 65536 (99999
    binds 34463, -1 binds 65535) without a word, so the port is checked here: ``*`` or 0..65535."""
    transport, sep, rest = text.partition("://")
    if not sep or not rest or transport not in ("tcp", "ipc", "inproc"):
        raise argparse.ArgumentTypeError(f"expected an endpoint like tcp://127.0.0.1:5555, got {text!r}")
    if transport == "tcp":
        host, colon, port = rest.rpartition(":")
        if not colon or not host:
            raise argparse.ArgumentTypeError(f"expected tcp://HOST:PORT, got {text!r}")
        if port != "*" and not (port.isdigit() and 0 <= int(port) <= 65535):
            raise argparse.ArgumentTypeError(f"the port of {text!r} must be * or 0..65535")
    return text


def key_value(text: str) -> tuple[str, float]:
    key, sep, value = text.partition("=")
    try:
        if not sep or not key:
            raise ValueError
        return key, float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected KEY=NUMBER, got {text!r}") from None


def number_in(lo: float, hi: float, what: str, kind: type = float, above_lo: bool = False):
    """An argparse type: a ``kind`` number in [lo, hi] (``above_lo``: in (lo, hi]), whose
    error names ``what`` and the range. One checker for every numeric option of the CLI."""
    interval = f"{'(' if above_lo else '['}{lo:g}, {hi:g}]"

    def check(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not ((lo < value) if above_lo else (lo <= value)) or not value <= hi:
            raise argparse.ArgumentTypeError(f"expected {what} in {interval}, got {text!r}")
        return value

    check.__name__ = what.replace(" ", "_")          # argparse names the type in its errors
    return check


fraction = number_in(0, 1, "a number", above_lo=True)


def json_safe(value):
    """``value`` with every non-finite float replaced by None: JSON has no Infinity or NaN
    (RFC 8259). A region no rendering touched, such as the eyes of a ``--points mouth``
    model, has zero error and so no PSNR."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def emit(result: dict, as_json: bool) -> None:
    """Print ``result`` as one JSON object, or as aligned ``key: value`` lines."""
    if as_json:
        print(json.dumps(json_safe(result), allow_nan=False))
        return
    width = max(len(k) for k in result)
    for key, value in result.items():
        print(f"{key:>{width}}: {value}")


kbit_rate = number_in(0.05, 1000, "kbit/s")


def frames_per_packet(text: str) -> int:
    value = positive_int(text)
    if value > 16:
        raise argparse.ArgumentTypeError(f"expected 1..16 frames per packet, got {text!r}")
    return value


interval_seconds = number_in(0, 60, "seconds", above_lo=True)


def frame_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH, e.g. 360x288, got {text!r}") from None
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise argparse.ArgumentTypeError(f"expected sizes in 16..4096, got {text!r}")
    return w, h
