"""The broadcast: a stream over ZeroMQ PUB/SUB, relays, and model delivery (spec/wire.md).

===============  ==============================================================
module           what
===============  ==============================================================
``wire``         the messages: envelope, HEADER / PACKET / END, model request and reply
``batch``        ``Batcher``: packets aggregated into version-2 messages, HEADERs when due
``publisher``    ``Publisher``: sends a source in real time, serves its model file
``relay``        ``Relay``: one SUB to one PUB, answers model requests from its cache
``receiver``     ``Receiver``: messages in, decoded frames out, bad input counted
``models``       fetching, checking and caching model files
``sockets``      socket options, CURVE keys
``loopback``     helpers for tests and benchmarks on 127.0.0.1
===============  ==============================================================

The player (jitter buffer, rendering, live view) is ``facecast.player``.
"""

from facecast.lazy import lazy_exports

__all__, __getattr__ = lazy_exports(__name__, {
    ".batch": ["Batcher"],
    ".models": ["ModelCache", "ModelFetchError", "fetch_model"],
    ".publisher": ["Publisher", "Source"],
    ".receiver": ["ForeignModelError", "LossModel", "Received", "Receiver"],
    ".relay": ["Relay"],
    ".sockets": ["Curve", "NetError", "load_curve"],
    ".wire": ["WireError"],
})
