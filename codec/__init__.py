"""The bitstream codec: per-frame parameters in, packets out, and back (spec/bitstream.md).

    from facecast.codec import plan_two_pass, encode_all, Decoder

``bitstream`` (the stream header, packets, stream file and the reference decoder),
``entropy`` (the range coder), ``quantise`` (the numbers both ends share),
``encoder`` and ``ratecontrol`` (a target in kbit/s to components and steps).
"""

from facecast.lazy import lazy_exports

__all__, __getattr__ = lazy_exports(__name__, {
    ".bitstream": ["Decoder", "Packet", "StreamHeader", "read_stream", "split_stream",
                   "stream_bytes", "write_stream"],
    ".encoder": ["Encoder", "EncoderSettings", "encode_all", "frames_of"],
    ".ratecontrol": ["plan_stream", "plan_two_pass"],
})
