"""Output plugins: where the player's rebuilt faces go on the receiving side.

``facecast play`` renders each output frame once and hands it to every output
it was given. An output is chosen by name, with an optional argument after a
colon (``--to NAME[:ARG]``, repeatable); the older flags are the same outputs.
The registry, ``outputs``, lives with the built-ins in player/sinks.py (they
need PyAV and the HTTP server, which sit above this layer); this module holds
what a plugin is written against.

========  ============================  =====================================  ==============
name      ARG                           frames go to                           old flag
========  ============================  =====================================  ==============
``mp4``   PATH (required)               an H.264 mp4, encoded in its own       ``-o OUT.mp4``
                                        thread, renamed into place at the end
``raw``   PATH, or ``-`` / none:        raw rgb24 frames back to back (size    ``-o -``
          standard output               in the JSON summary), e.g. a pipe
``view``  PORT (default 0: any free)    a live page on 127.0.0.1 (MJPEG and    ``--view PORT``
                                        the stream's state, player/liveview)
========  ============================  =====================================  ==============

Writing a plugin
----------------
An output is an object with ``name`` (str, no colon), ``description`` (str, one
line, starting with what ARG is) and ``open(arg, context) -> Sink``:

- ``arg``: the text after ``NAME:``, or None when there was none; refuse a bad
  one with ``PluginError`` naming ``context.option`` (how the user asked);
- ``context``: an ``OutputContext`` (``option``, ``log``, ``stdout``);
- the ``Sink`` it returns has ``write(frame: OutputFrame)`` and ``close()``.
  ``write`` is called on the player's thread at each frame's display time, so
  anything slow belongs in a thread of the sink's own (the mp4 sink's encoder
  runs in one); ``close`` is called once, after the last frame or if no frame
  ever came, and may raise to report what went wrong. A sink that writes to
  ``context.stdout`` sets ``uses_stdout = True`` so the summary goes to stderr.

An ``OutputFrame`` is ``image`` (RGB uint8, (h, w, 3), the same size for a whole
run), ``time_s`` (its display time in seconds from the first output frame:
``index / fps``; a frame the player skipped because it fell behind leaves a gap),
``index``, ``fps`` (the output rate: the stream's, or ``--fps``), ``concealed``
(the vector was interpolated across a loss or extrapolated), ``stream_time``
(in stream frames; NaN while holding between publisher sessions), ``params``
(the ``FrameParams`` it was rendered from) and ``state()``, the player's state (model, bitrate, loss, latency) as plain JSON
values, computed when called. Sizes and rates are known at the first frame, so
a sink that needs them starts there.

Register a third-party output through the ``facecast.outputs`` entry-point group
(``tests/test_outputs.py`` runs one contract over every registered output, and
installs ``examples/facecast-npy-output`` and plays into it)::

    [project.entry-points."facecast.outputs"]
    npy = "facecast_npy_output:NpyOutput"
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import BinaryIO, Protocol

import numpy as np

from facecast.errors import PluginError
from facecast.params import FrameParams

__all__ = ["Output", "Sink", "OutputFrame", "OutputContext", "parse_output"]


@dataclass(frozen=True, eq=False)
class OutputFrame:
    """One rendered frame at its display time (see the module docstring)."""

    image: np.ndarray
    time_s: float
    index: int
    fps: float
    concealed: bool = False
    stream_time: float = float("nan")
    state: Callable[[], dict] = field(default=dict, repr=False)
    params: FrameParams | None = None     # the parameters it was rendered from (an avatar
                                          # output may want them rather than the pixels)


def _log(text: str) -> None:
    print(f"facecast: {text}", file=sys.stderr, flush=True)


@dataclass(frozen=True)
class OutputContext:
    """What an output is opened with besides its ARG."""

    option: str = ""                               # e.g. "--to view:8080", for error messages
    log: Callable[[str], None] = _log              # one line to the user (stderr)
    stdout: BinaryIO | None = None                 # None: sys.stdout.buffer

    def standard_output(self) -> BinaryIO:
        return self.stdout if self.stdout is not None else sys.stdout.buffer


class Sink(Protocol):
    """An opened output: frames in, one close at the end."""

    def write(self, frame: OutputFrame) -> None:
        ...

    def close(self) -> None:
        ...


class Output(Protocol):
    """What an output plugin provides (see the module docstring)."""

    name: str
    description: str

    def open(self, arg: str | None, context: OutputContext) -> Sink:
        """A sink for ``arg``; ``PluginError`` naming ``context.option`` if ``arg`` is unusable."""
        ...


def parse_output(text: str) -> tuple[str, str | None]:
    """``"NAME[:ARG]"`` as ``(NAME, ARG or None)``; the name is everything before the first colon."""
    name, colon, arg = text.partition(":")
    if not name:
        raise PluginError(f"--to {text!r}: expected NAME[:ARG], e.g. mp4:out.mp4")
    return name, (arg if colon else None)
