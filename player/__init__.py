"""Playback and output: rebuilt frames to files, to pipes and to a live page."""

from facecast.player.liveview import LiveView
from facecast.player.mp4 import VideoWriteError, write_mp4
from facecast.player.playback import Player
from facecast.player.timeline import Timeline

__all__ = ["LiveView", "Player", "Timeline", "VideoWriteError", "write_mp4"]
