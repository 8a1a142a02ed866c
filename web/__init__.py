"""The receiver in a browser: the page, its JavaScript, and the server that carries the
stream to it over a WebSocket (issue 15; spec/wire.md "WebSocket").

===============  ==============================================================
module           what
===============  ==============================================================
``server``       ``WebServer``: one port for the page, the models by id and the stream
``static/``      the page: ``index.html``, ``app.js`` (display, stats), ``receiver.js``
                 (messages in, frames out), the decoder and renderer modules
===============  ==============================================================

The server needs the optional extra ``web`` (the ``websockets`` library); without it,
``--websocket`` is a one-line error naming the extra.
"""

from facecast.lazy import lazy_exports

__all__, __getattr__ = lazy_exports(__name__, {
    ".server": ["WebError", "WebServer"],
})
