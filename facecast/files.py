"""Writing a file safely, and reading one that must be a regular file of bounded size.

Every writer that replaces a file does it the same way: the bytes go to a fresh
temporary file created *exclusively* in the target's folder (``O_CREAT | O_EXCL``,
so an existing name, a planted symlink among them, is never opened, never followed,
never truncated), under a random name, which is then renamed over the target with
``os.replace``. A failure removes the temporary file and leaves the target as it was.
A symlink at the target's own name is replaced by the new file, not followed.

    from facecast.files import write_bytes, atomic_write, atomic_path
    write_bytes(path, data)                      # bytes, then rename
    with atomic_write(path, "w") as f: ...      # a file object (text or binary)
    with atomic_path(path) as tmp: ...          # a name, for libraries that open by name (PyAV)

Readers that take a file from the command line or the network use ``read_regular``:
it opens without blocking (a FIFO would otherwise hang the open), refuses anything
but a regular file (a directory, a FIFO, ``/dev/zero``, a socket) and any file larger
than the caller's limit, and never reads more than the size it checked.

Errors are ``OSError`` (callers turn them into their own one-line errors); the
message, ``strerror``, says what is wrong without the path.
"""

from __future__ import annotations

import errno
import os
import secrets
import stat
from contextlib import contextmanager
from pathlib import Path

__all__ = ["atomic_write", "atomic_path", "write_bytes", "write_text", "read_regular",
           "open_regular", "file_kind", "temp_name"]

_TRIES = 16        # fresh names tried when one exists already (it never does, but for a planted one)
_O_BINARY = getattr(os, "O_BINARY", 0)
_O_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_O_CLOEXEC = getattr(os, "O_CLOEXEC", 0)
_O_NONBLOCK = getattr(os, "O_NONBLOCK", 0)


def temp_name(target: Path, suffix: str = ".part") -> Path:
    """A fresh temporary name beside ``target``: hidden, random, ending ``suffix``."""
    return target.with_name(f".{target.name}.{secrets.token_hex(8)}{suffix}")


def _create(target: Path, mode: int, suffix: str = ".part") -> tuple[int, Path]:
    """(fd, name) of a new file created exclusively beside ``target``."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | _O_NOFOLLOW | _O_CLOEXEC | _O_BINARY
    for _ in range(_TRIES):
        tmp = temp_name(target, suffix)
        try:
            return os.open(tmp, flags, mode), tmp
        except FileExistsError:
            continue                       # someone's file (or symlink) under that name: not ours
    raise FileExistsError(errno.EEXIST, f"no free temporary name beside {target.name} "
                          f"after {_TRIES} tries")


def _unlink(tmp: Path) -> None:
    try:
        os.unlink(tmp)
    except OSError:
        pass


def _fsync_folder(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path, mode: int = 0o644, suffix: str = ".part"):
    """Yield the name of a fresh, empty temporary file beside ``path`` (created
    exclusively, ``mode`` less the umask); when the block ends normally, rename it over
    ``path``; if it raises, remove it. For libraries that open a file by name."""
    target = Path(os.path.abspath(os.fspath(path)))
    fd, tmp = _create(target, mode, suffix)
    os.close(fd)
    try:
        yield tmp
        os.replace(tmp, target)
    except BaseException:
        _unlink(tmp)
        raise


@contextmanager
def atomic_write(path, open_mode: str = "wb", mode: int = 0o644, encoding: str | None = None,
                 durable: bool = False, suffix: str = ".part"):
    """Yield a file object (``open_mode`` "wb" or "w") on a fresh temporary file beside
    ``path``; when the block ends normally, flush it (and fsync it and the folder if
    ``durable``) and rename it over ``path``; if it raises, remove it."""
    if open_mode not in ("wb", "w"):
        raise ValueError(f"open_mode: {open_mode!r}, 'wb' or 'w'")
    target = Path(os.path.abspath(os.fspath(path)))
    fd, tmp = _create(target, mode, suffix)
    try:
        with os.fdopen(fd, open_mode, encoding=encoding if open_mode == "w" else None) as f:
            yield f
            f.flush()
            if durable:
                os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        _unlink(tmp)
        raise
    if durable:
        _fsync_folder(target.parent)


def write_bytes(path, data, mode: int = 0o644, durable: bool = False) -> None:
    """Replace ``path`` by ``data`` (bytes-like) through an exclusive temporary file."""
    with atomic_write(path, "wb", mode=mode, durable=durable) as f:
        f.write(data)


def write_text(path, text: str, mode: int = 0o644, encoding: str = "utf-8") -> None:
    """Replace ``path`` by ``text`` through an exclusive temporary file."""
    with atomic_write(path, "w", mode=mode, encoding=encoding) as f:
        f.write(text)


# ---------------------------------------------------------------- reading

_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def file_kind(st: os.stat_result) -> str:
    """What a file that is not a regular file is, in words ("a directory", "a FIFO", ...)."""
    for test, name in _KINDS:
        if test(st.st_mode):
            return name
    return "not a regular file"


def open_regular(path, max_bytes: int | None = None, limit_name: str = ""):
    """``(binary file object, size)`` of the regular file at ``path``, opened without
    blocking; OSError (strerror saying why) if it is not a regular file or is larger
    than ``max_bytes``."""
    fd = os.open(path, os.O_RDONLY | _O_NONBLOCK | _O_CLOEXEC | _O_BINARY)
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise OSError(errno.EINVAL, f"not a regular file ({file_kind(st)})")
        if max_bytes is not None and st.st_size > max_bytes:
            raise OSError(errno.EFBIG, f"{st.st_size:,} bytes, more than the limit of {max_bytes:,}"
                          + (f" ({limit_name})" if limit_name else ""))
        if _O_NONBLOCK:
            os.set_blocking(fd, True)
        f = os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise
    return f, st.st_size


def read_regular(path, max_bytes: int, limit_name: str = "") -> bytes:
    """Every byte of the regular file at ``path``, which may hold at most ``max_bytes``;
    OSError if it is not a regular file, is larger, or grows while it is read."""
    f, size = open_regular(path, max_bytes, limit_name)
    with f:
        data = f.read(size)
        if len(data) != size or f.read(1):
            raise OSError(errno.EIO, "the file changed while it was being read")
    return data
