"""The model-based codec: the combined model of a talker, its file format, and the bitstream.

    from facecast.codec import load_model, plan_two_pass, encode_all, Decoder
"""

from facecast.codec.bitstream import (Decoder, FrameParams, Packet, StreamHeader, read_stream,
                                      split_stream, stream_bytes, write_stream)
from facecast.codec.build import build_model
from facecast.codec.encoder import Encoder, EncoderSettings, encode_all, frames_of
from facecast.codec.model import Model, instance, project, render
from facecast.codec.modelio import load_model, model_info, save_model
from facecast.codec.ratecontrol import Sequence, plan_stream, plan_two_pass

__all__ = ["Decoder", "Encoder", "EncoderSettings", "FrameParams", "Model", "Packet", "Sequence",
           "StreamHeader", "build_model", "encode_all", "frames_of", "instance", "load_model",
           "model_info", "plan_stream", "plan_two_pass", "project", "read_stream", "render",
           "save_model", "split_stream", "stream_bytes", "write_stream"]
