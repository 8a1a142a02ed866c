"""Playback and output: rebuilt frames to files (and, later, to screens)."""

from facecast.player.mp4 import VideoWriteError, write_mp4

__all__ = ["VideoWriteError", "write_mp4"]
