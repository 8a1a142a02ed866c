"""The model-based codec: the combined model of a talker and its file format."""

from facecast.codec.build import build_model
from facecast.codec.model import Model, instance, project, render
from facecast.codec.modelio import load_model, model_info, save_model

__all__ = ["Model", "build_model", "instance", "load_model", "model_info", "project",
           "render", "save_model"]
