"""The broadcast: a stream over ZeroMQ PUB/SUB, relays, and model delivery (spec/wire.md).

===============  ==============================================================
module           what
===============  ==============================================================
``wire``         the messages: envelope, HEADER / PACKET / END, model request and reply
``publisher``    ``Publisher``: sends a source in real time, serves its model file
``relay``        ``Relay``: one SUB to one PUB, answers model requests from its cache
``receiver``     ``Receiver``: messages in, decoded frames out, bad input counted
``models``       fetching, checking and caching model files
``sockets``      socket options, CURVE keys
``loopback``     helpers for tests and benchmarks on 127.0.0.1
===============  ==============================================================

The player (jitter buffer, rendering, live view) is ``facecast.player``.
"""

from facecast.net.models import ModelCache, ModelFetchError, fetch_model
from facecast.net.publisher import Publisher, Source
from facecast.net.receiver import ForeignModelError, LossModel, Received, Receiver
from facecast.net.relay import Relay
from facecast.net.sockets import Curve, NetError, load_curve
from facecast.net.wire import WireError

__all__ = ["Publisher", "Source", "Relay", "Receiver", "Received", "LossModel", "ForeignModelError",
           "ModelCache", "ModelFetchError", "fetch_model", "Curve", "NetError", "load_curve", "WireError"]
