"""An HTTP server for loopback that serves a bounded number of connections at once,
and a request reader that cannot be held open by a client trickling bytes.

Both of facecast's web servers (the player's live view, the perceptual test) use it:
beyond ``max_connections`` a connection is answered ``busy_reply`` (a whole 503
response) and closed at once, so slow or silent clients cannot pile up one thread each;
an error in a connection is one line (``log``), never a traceback.
"""

from __future__ import annotations

import io
import socket
import sys
import threading
import time
from http.server import ThreadingHTTPServer


class BoundedServer(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, address, handler, max_connections: int, busy_reply: bytes, log=None,
                 log_os_errors: bool = True):
        self.stats = {"busy": 0, "failed": 0}
        self._log_os_errors = log_os_errors
        self._stats_lock = threading.Lock()
        self._slots = threading.BoundedSemaphore(max_connections)
        self._busy_reply = busy_reply
        self._log = log
        super().__init__(address, handler)

    def count(self, what: str) -> None:
        with self._stats_lock:
            self.stats[what] = self.stats.get(what, 0) + 1

    def process_request(self, request, client_address):
        if not self._slots.acquire(blocking=False):
            self.count("busy")
            try:
                request.settimeout(0.5)
                request.sendall(self._busy_reply)
            except OSError:
                pass
            self.shutdown_request(request)
            return
        try:
            super().process_request(request, client_address)
        except BaseException:
            self._slots.release()
            raise

    def process_request_thread(self, request, client_address):
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._slots.release()

    def handle_error(self, request, client_address):
        exc = sys.exc_info()[1]
        if isinstance(exc, OSError) and not self._log_os_errors:     # the client went away
            return
        self.count("failed")
        if self._log is not None:
            self._log(f"connection from {client_address[0] if client_address else '-'}: "
                      f"{type(exc).__name__}: {exc}")


class DeadlineReader(io.RawIOBase):
    """The socket's reading side: each read waits at most ``per_read`` seconds, and none
    starts after ``deadline`` (time.monotonic()): a client trickling a byte at a time is
    cut off at the deadline."""

    def __init__(self, sock: socket.socket, deadline: float, per_read: float):
        super().__init__()
        self._sock, self._deadline, self._per_read = sock, deadline, per_read

    def readable(self) -> bool:
        return True

    def readinto(self, buffer) -> int:
        left = self._deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError("the request did not arrive in time")
        self._sock.settimeout(min(self._per_read, left))
        return self._sock.recv_into(buffer)
