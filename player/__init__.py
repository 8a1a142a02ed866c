"""Playback and output: rebuilt frames to files, to pipes and to a live page."""

from facecast.lazy import lazy_exports

__all__, __getattr__ = lazy_exports(__name__, {
    ".liveview": ["LiveView"],
    ".mp4": ["VideoWriteError", "write_mp4"],
    ".playback": ["Player"],
    ".sinks": ["open_output", "outputs"],
    ".timeline": ["Timeline"],
})
