"""The output plugins' registry and the built-in outputs: an mp4 file, raw frames, the live view.

Each output (``mp4``, ``raw``, ``view``) is an ``Output`` (plugins/outputs.py, where
the protocol and the table of built-ins are) whose ``open`` returns a ``Sink``:
``write(frame: OutputFrame)`` at the frame's display time, and ``close()`` once
at the end. ``outputs`` finds third-party ones through the ``facecast.outputs``
entry-point group. Code may also build the sinks directly, as the tests do.
"""

from __future__ import annotations

import queue
import sys
import threading
from dataclasses import dataclass

import numpy as np

from facecast.errors import PluginError
from facecast.plugins.outputs import Output, OutputContext, Sink
from facecast.plugins.registry import Registry

__all__ = ["outputs", "open_output", "Mp4Output", "RawOutput", "ViewOutput", "Mp4Sink", "RawSink",
           "ViewSink"]


class Mp4Sink:
    """H.264 mp4 through ``write_mp4``, encoding in its own thread so rendering never waits on x264."""

    def __init__(self, path, fps: float | None = None, crf: int = 18):
        """``fps``: the file's rate; None takes the first frame's (the player's output rate)."""
        self.path, self.fps, self.crf = path, fps, crf
        self._queue: queue.Queue = queue.Queue(maxsize=64)
        self._error: BaseException | None = None
        self._thread: threading.Thread | None = None
        self.count = 0
        self.sound = False          # the file has an audio stream (the stream announced one)
        self.audio_samples = 0

    def write_audio(self, chunk) -> None:
        """Sound (a net/audio.py AudioChunk) at its presentation time; kept if the file has
        an audio stream (decided at the first frame, by the stream's announcement)."""
        if self.sound and self._error is None:
            self._queue.put(("audio", chunk))

    def _start(self, fps: float) -> None:
        """The writer thread: ``write_mp4`` of the queued frames, or, for an mp4 with
        sound, ``write_av_mp4`` of the queued ("video", ...) and ("audio", ...) items."""
        from facecast.player.mp4 import write_av_mp4, write_mp4

        def items():
            while True:
                item = self._queue.get()
                if item is None:
                    return
                yield item

        def work():
            try:
                if self.sound:
                    self.count, self.audio_samples = write_av_mp4(self.path, items(), fps=fps,
                                                                  crf=self.crf)
                else:
                    self.count = write_mp4(self.path, items(), fps=fps, crf=self.crf)
            except BaseException as exc:      # reported by close(), in the player's thread
                self._error = exc
                while self._queue.get() is not None:   # drain so write() never blocks forever
                    pass

        self._thread = threading.Thread(target=work, name="facecast-mp4", daemon=True)
        self._thread.start()

    def write(self, frame) -> None:
        if self._thread is None:
            try:
                self.sound = bool(frame.state().get("audio"))
            except Exception:  # noqa: BLE001 - a frame whose state says nothing: no sound
                self.sound = False
            fps = self.fps if self.fps is not None else frame.fps
            self._start(fps)
        if self._error is None:
            self._queue.put(("video", frame.image, frame.stream_time) if self.sound else frame.image)

    def close(self) -> None:
        from facecast.player.mp4 import VideoWriteError

        if self._thread is None:
            return                             # no frame arrived: the player reports that itself
        self._queue.put(None)
        self._thread.join()
        if isinstance(self._error, VideoWriteError) and "no frames" in str(self._error):
            return                             # nothing arrived: the player reports that itself
        if self._error is not None:
            raise self._error


class RawSink:
    """Raw rgb24 frames, one after another, on a binary stream (stdout: ``| ffplay -f rawvideo ...``)."""

    def __init__(self, stream=None, owns: bool = False):
        """``stream`` (default stdout); ``owns``: close it at the end (a file the sink opened)."""
        self.stream = stream or sys.stdout.buffer
        self.owns = owns
        self.uses_stdout = stream is None
        self.count = 0
        self.closed_pipe = False

    def write(self, frame) -> None:
        if self.closed_pipe:
            return
        try:
            self.stream.write(np.ascontiguousarray(frame.image).tobytes())
            self.count += 1
        except BrokenPipeError:
            self.closed_pipe = True             # the reader went away; keep playing elsewhere

    def close(self) -> None:
        try:
            self.stream.flush()
        except (BrokenPipeError, ValueError):
            pass
        if self.owns:
            try:
                self.stream.close()
            except (BrokenPipeError, ValueError):
                pass


class ViewSink:
    """Frames and the player's state to a LiveView."""

    def __init__(self, view, owns: bool = False):
        """``owns``: close ``view`` (its HTTP server) at the end."""
        self.view = view
        self.owns = owns

    def write(self, frame) -> None:
        self.view.update(frame.image, frame.state())

    def write_audio(self, chunk) -> None:
        """Sound (a net/audio.py AudioChunk) for the page's WebAudio (``GET /audio.pcm``)."""
        self.view.audio(chunk.pcm, chunk.due)

    def close(self) -> None:
        if self.owns:
            self.view.close()


# ---------------------------------------------------------------- the built-in output plugins


@dataclass(frozen=True)
class Mp4Output:
    name: str = "mp4"
    description: str = "PATH: an H.264 mp4 file (yuv420p, crf 18), renamed into place at the end"
    crf: int = 18

    def open(self, arg, context):
        if not arg:
            raise PluginError(f"{context.option or 'output mp4'}: needs a file name, mp4:PATH")
        return Mp4Sink(arg, crf=self.crf)


@dataclass(frozen=True)
class RawOutput:
    name: str = "raw"
    description: str = "[PATH]: raw rgb24 frames back to back, to PATH or (- or none) standard output"

    def open(self, arg, context):
        if arg in (None, "", "-"):
            sink = RawSink(context.standard_output())
            sink.uses_stdout = True
            return sink
        try:
            stream = open(arg, "wb")           # a file or a named pipe (blocks until a reader opens it)
        except OSError as exc:
            raise PluginError(f"{context.option or 'output raw'}: cannot open {arg}: "
                              f"{exc.strerror or exc}") from None
        return RawSink(stream, owns=True)


@dataclass(frozen=True)
class ViewOutput:
    name: str = "view"
    description: str = "[PORT]: a live page on http://127.0.0.1:PORT/ (default 0: any free port)"

    def open(self, arg, context):
        from facecast.player.liveview import LiveView

        option = context.option or f"output view:{arg or ''}"
        try:
            port = 0 if arg in (None, "") else int(arg)
        except ValueError:
            port = -1
        if not 0 <= port <= 65535:
            raise PluginError(f"{option}: expected a TCP port 0-65535 (0: any free), got {arg!r}")
        view = LiveView(port, label=option)
        context.log(f"live view at {view.url}")
        return ViewSink(view, owns=True)


def open_output(name: str, arg: str | None = None, context: OutputContext | None = None) -> Sink:
    """Open the registered output ``name`` with ``arg`` (PluginError lists the known names)."""
    plugin = outputs.get(name)
    if context is None:
        context = OutputContext(option=f"--to {name}" + ("" if arg is None else f":{arg}"))
    return plugin.open(arg, context)


outputs: Registry[Output] = Registry("output", Output, "facecast.outputs")
for _plugin in (Mp4Output(), RawOutput(), ViewOutput()):
    outputs.register(_plugin)
