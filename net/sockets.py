"""ZeroMQ socket set-up shared by the publisher, the relay and the player.

Every socket gets linger 0 (closing never blocks on unsent messages: a lossy
broadcast has nothing worth waiting for). CURVE (ZeroMQ's elliptic-curve
authentication and encryption, RFC 26) is optional and hop by hop: a server
(a publisher's or relay's bound sockets) holds a secret key; a client (a
player's or relay's connecting sockets) names the one server key it trusts and
so hears nothing from any other server. A server may also admit only listed
client keys (ZAP, through pyzmq's ThreadAuthenticator).

Key files are ZeroMQ certificates, as ``facecast keygen`` or
``zmq.auth.create_certificates`` writes them.
"""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

import zmq

from facecast.errors import FacecastError

__all__ = ["NetError", "Curve", "configure", "bind", "endpoint_host", "load_curve",
           "MAX_BROADCAST_FRAME", "MAX_REQUEST_FRAME", "MAX_REPLY_FRAME"]

# Hard caps at the transport (ZMQ_MAXMSGSIZE, per frame): libzmq drops a peer that sends
# more, before any of it is buffered for us. The parsers then check exact sizes.
MAX_BROADCAST_FRAME = 1 << 17         # the largest broadcast frame is a 65535-byte packet
MAX_REQUEST_FRAME = 4096              # a model request is 36 bytes (CURVE handshakes need more)
MAX_REPLY_FRAME = (1 << 20) + 256     # a model reply chunk is at most 1 MiB


class NetError(FacecastError, OSError):
    """A socket cannot be bound or connected, a key file is unusable, or a peer misbehaves."""


@dataclass(frozen=True)
class Curve:
    """CURVE keys for one process: its own pair, and the server key it trusts as a client."""

    public: bytes | None = None
    secret: bytes | None = None
    server_key: bytes | None = None        # as a client: accept only this server
    allowed_clients: str | None = None     # as a server: folder of client public keys (None: any)

    @property
    def serves(self) -> bool:
        return self.secret is not None

    @property
    def connects(self) -> bool:
        return self.server_key is not None


def _certificate(path: str, need_secret: bool) -> tuple[bytes, bytes | None]:
    import zmq.auth
    try:
        public, secret = zmq.auth.load_certificate(path)
    except (OSError, ValueError) as exc:
        raise NetError(f"{path}: not a ZeroMQ certificate: {exc}") from None
    if need_secret and secret is None:
        raise NetError(f"{path}: holds no secret key (use the .key_secret file)")
    return public, secret


def load_curve(secret_file: str | None = None, server_key_file: str | None = None,
               allowed_clients: str | None = None) -> Curve | None:
    """Curve settings from key files; None when none is given."""
    if not (secret_file or server_key_file or allowed_clients):
        return None
    if not zmq.has("curve"):
        raise NetError("CURVE keys given but this libzmq has no CURVE support")
    public = secret = server = None
    if secret_file:
        public, secret = _certificate(secret_file, need_secret=True)
    if server_key_file:
        server = _certificate(server_key_file, need_secret=False)[0]
    if allowed_clients and not os.path.isdir(allowed_clients):
        raise NetError(f"{allowed_clients}: not a folder of client public keys")
    return Curve(public, secret, server, allowed_clients)


_authenticators: dict[int, object] = {}


def _start_authenticator(ctx: zmq.Context, curve: Curve) -> None:
    # One ZAP handler per context; it must run before a CURVE server socket binds.
    if id(ctx) in _authenticators:
        return
    from zmq.auth.thread import ThreadAuthenticator
    auth = ThreadAuthenticator(ctx)
    auth.start()
    import zmq.auth
    auth.configure_curve(domain="*", location=curve.allowed_clients or zmq.auth.CURVE_ALLOW_ANY)
    _authenticators[id(ctx)] = auth


def stop_authenticator(ctx: zmq.Context) -> None:
    auth = _authenticators.pop(id(ctx), None)
    if auth is not None:
        auth.stop()


def configure(sock: zmq.Socket, curve: Curve | None, server: bool,
              max_frame: int | None = None) -> zmq.Socket:
    """Linger 0, an inbound frame cap, and CURVE as a server (bound) or a client (connecting)."""
    sock.setsockopt(zmq.LINGER, 0)
    if max_frame is not None:
        sock.setsockopt(zmq.MAXMSGSIZE, max_frame)
    if curve is None:
        return sock
    if server and curve.serves:
        if curve.allowed_clients:
            _start_authenticator(sock.context, curve)
        sock.curve_secretkey = curve.secret
        sock.curve_publickey = curve.public
        sock.curve_server = True
    elif not server and curve.connects:
        public, secret = (curve.public, curve.secret) if curve.secret else zmq.curve_keypair()
        sock.curve_serverkey = curve.server_key
        sock.curve_publickey = public
        sock.curve_secretkey = secret
    return sock


def bind(sock: zmq.Socket, endpoint: str) -> str:
    """Bind and return the endpoint actually bound (``tcp://127.0.0.1:*`` picks a free port)."""
    try:
        sock.bind(endpoint)
    except zmq.ZMQError as exc:
        raise NetError(f"--bind {endpoint}: cannot bind: {exc}") from None
    return sock.getsockopt_string(zmq.LAST_ENDPOINT)


def connect(sock: zmq.Socket, endpoint: str) -> None:
    try:
        sock.connect(endpoint)
    except zmq.ZMQError as exc:
        raise NetError(f"--connect {endpoint}: cannot connect: {exc}") from None


def endpoint_host(endpoint: str) -> str:
    """The host of a tcp:// endpoint ('127.0.0.1' from 'tcp://127.0.0.1:5555')."""
    parts = urlsplit(endpoint)
    if parts.scheme != "tcp" or not parts.hostname:
        raise NetError(f"{endpoint}: the model service needs a tcp:// endpoint (or give --model-endpoint)")
    host = parts.hostname
    return "127.0.0.1" if host in ("*", "0.0.0.0") else host


def endpoint_port(endpoint: str) -> int:
    parts = urlsplit(endpoint)
    if parts.port is None:
        raise NetError(f"{endpoint}: no port")
    return parts.port


# ---------------------------------------------------------------- key files


_SECRET_BANNER = """#   ****  Generated on {0} by facecast keygen  ****
#   ZeroMQ CURVE **Secret** Certificate
#   DO NOT PROVIDE THIS FILE TO OTHER USERS nor change its permissions.

"""
_PUBLIC_BANNER = """#   ****  Generated on {0} by facecast keygen  ****
#   ZeroMQ CURVE Public Certificate
#   Exchange securely, or use a secure mechanism to verify the contents
#   of this file after exchange.

"""


def _write_new(path: Path, text: str, mode: int) -> None:
    """Create ``path`` with ``mode`` from the first byte (never another mode, even for a moment);
    an existing file is an error, never overwritten."""
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, mode)
    except FileExistsError:
        raise NetError(f"{path}: already exists; not overwritten (remove it, or choose another NAME)") \
            from None
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)


def write_key_pair(folder, name: str) -> tuple[Path, Path]:
    """``NAME.key`` (public, 0644) and ``NAME.key_secret`` (0600 from creation) in ``folder``, in the
    format of ZeroMQ certificates (``zmq.auth.load_certificate`` reads them)."""
    if not name or name in (".", "..") or "/" in name or os.sep in name or "\0" in name:
        raise NetError(f"keygen: NAME {name!r} must be a plain file name")
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise NetError(f"{folder}: cannot make the key folder: {exc.strerror or exc}") from None
    public_key, secret_key = (k.decode("ascii") for k in zmq.curve_keypair())
    now = datetime.datetime.now()
    public, secret = folder / f"{name}.key", folder / f"{name}.key_secret"
    curve = f'metadata\ncurve\n    public-key = "{public_key}"\n'
    _write_new(secret, _SECRET_BANNER.format(now) + curve + f'    secret-key = "{secret_key}"\n', 0o600)
    try:
        _write_new(public, _PUBLIC_BANNER.format(now) + curve, 0o644)
    except BaseException:
        secret.unlink(missing_ok=True)
        raise
    return public, secret
