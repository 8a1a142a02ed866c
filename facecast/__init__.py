"""facecast: a model-based streaming codec for a video-realistic talking face."""

__version__ = "0.1.0"
