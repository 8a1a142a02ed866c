"""The relay: one SUB in, one PUB out, and a model service answering from its cache.

Fan-out to many receivers, or across networks, is a chain of relays. The relay
forwards every well-formed message unchanged (envelope, counters and send times
included, so receivers measure loss and latency end to end) with two exceptions:
a malformed message is counted and dropped (it never reaches the receivers),
and a HEADER's info map gets the relay's own model-service port, so receivers
ask the relay, not the publisher, for the model. The first time the relay sees
a model id it lacks, it fetches that model from upstream (in a thread; forwarding
never waits), checks its hash and caches it; until then it answers "unknown
model" and receivers ask again at the next HEADER.

It reads wire versions 1 and 2 and forwards each as it came. Its downstream socket is
an XPUB whose welcome message (ZMQ_XPUB_WELCOME_MSG, sent by libzmq to every new
subscriber first) is the current session's version-2 HEADER, with the session's whole
info map and the relay's model port: a receiver that joins the relay gets the stream
header at once, though the broadcast carries it only every few seconds (spec/wire.md,
"Headers and late joiners"). The subscriptions the XPUB hands up are read and dropped,
at most ``MAX_SUBSCRIPTIONS_PER_PASS`` a pass.

It is ZeroMQ's proxy pattern written out, rather than ``zmq.proxy``, because
those exceptions need to look inside messages.

Against a hostile upstream or downstream (spec/wire.md, "Limits"): a HEADER whose
stream header does not parse is forwarded (the spec says so) but starts no fetch;
at most ``MAX_FETCHES`` fetches run at once (others wait for a later HEADER,
``fetches_deferred``); a model service that cannot be reached (an upstream of
another transport than tcp://, say) is counted in ``fetch_errors``, never raised;
at most ``MAX_MODELS_IN_MEMORY`` model files are held in memory; each pass of the
loop answers at most ``MAX_REQUESTS_PER_PASS`` model requests, and a downstream
peer that does not read its replies has at most ``MODEL_SNDHWM`` of them queued.
Anything else that goes wrong with one message is counted in ``internal_errors``
and the message dropped: the relay keeps serving.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict

import zmq
from facecast.codec.bitstream import StreamHeader
from facecast.net import wire
from facecast.net.models import (
    CHUNK_BYTES,
    MODEL_SNDHWM,
    ModelCache,
    ModelFetchError,
    answer_request,
    fetch_model,
    model_service_bind,
)
from facecast.net.sockets import (
    MAX_BROADCAST_FRAME,
    MAX_REQUEST_FRAME,
    Curve,
    bind,
    configure,
    connect,
    endpoint_host,
)

from facecast.errors import BitstreamError, FacecastError

__all__ = ["HWM", "MAX_FETCHES", "MAX_MODELS_IN_MEMORY", "MAX_REQUESTS_PER_PASS",
           "MAX_SUBSCRIPTIONS_PER_PASS", "Relay"]

MAX_FETCHES = 2                 # model fetches from upstream at once
MAX_MODELS_IN_MEMORY = 4        # model files held in memory for answering (the newest used)
MAX_REQUESTS_PER_PASS = 100     # model requests answered before the loop checks stop again
HWM = 1000                      # messages queued upstream (SUB) and per subscriber (PUB)
MAX_SUBSCRIPTIONS_PER_PASS = 1000   # subscription messages read (and dropped) per pass of the loop
LOG_INTERVAL_S = 1.0            # at most one fetch error logged a second (all are counted)


class Relay:
    def __init__(self, connect_endpoint: str, bind_endpoint: str, cache_dir=None,
                 upstream_curve: Curve | None = None, downstream_curve: Curve | None = None,
                 model_bind: str | None = None, upstream_model_endpoint: str | None = None,
                 ctx: zmq.Context | None = None, log=None):
        self.ctx = ctx or zmq.Context.instance()
        self.upstream = connect_endpoint
        self.upstream_curve = upstream_curve
        self.upstream_model_endpoint = upstream_model_endpoint
        self.cache = ModelCache(cache_dir)
        self.log = log or (lambda text: None)
        self.sub = self._subscribe()
        # XPUB, for its welcome message; what subscribers send it is at most a request's size.
        self.pub = configure(self.ctx.socket(zmq.XPUB), downstream_curve, server=True,
                             max_frame=MAX_REQUEST_FRAME)
        self.pub.setsockopt(zmq.SNDHWM, HWM)
        self.endpoint = bind(self.pub, bind_endpoint)
        self.models = configure(self.ctx.socket(zmq.ROUTER), downstream_curve, server=True,
                                max_frame=MAX_REQUEST_FRAME)
        self.models.setsockopt(zmq.SNDHWM, MODEL_SNDHWM)
        if model_bind is None:
            model_bind = model_service_bind(self.endpoint)     # beside the broadcast (net/models.py)
        self.model_endpoint = bind(self.models, model_bind) if model_bind else None
        self.model_port = int(self.model_endpoint.rsplit(":", 1)[1]) if self.model_endpoint else 0
        self._memory: OrderedDict[str, bytes] = OrderedDict()
        self._fetching: set[str] = set()
        self._lock = threading.Lock()
        self.stats = {"forwarded": 0, "malformed": 0, "model_requests": 0, "models_fetched": 0,
                      "fetch_errors": 0, "fetches_deferred": 0, "unparsed_headers": 0,
                      "internal_errors": 0, "resubscribed": 0, "subscriptions": 0, "welcomes": 0}
        # The version-2 session whose HEADER is the welcome, and that session's info so far.
        self._welcome_session: int | None = None
        self._welcome_info: dict = {}
        self._welcome: bytes = b""
        self.last_error: str | None = None
        self._last_log = -LOG_INTERVAL_S
        # A web server (web/server.py; `relay --websocket`): what the relay forwards and its
        # welcome go to it too, unchanged; it serves the relay's models (``_lookup``). None: no web.
        self.web = None

    def _subscribe(self) -> zmq.Socket:
        sub = configure(self.ctx.socket(zmq.SUB), self.upstream_curve, server=False,
                        max_frame=MAX_BROADCAST_FRAME)
        sub.setsockopt(zmq.RCVHWM, HWM)
        for topic in wire.TOPICS:                   # every wire version (before connecting: the
            sub.setsockopt(zmq.SUBSCRIBE, topic)    # upstream's welcome is the first message)
        connect(sub, self.upstream)
        return sub

    def _remember(self, model_id: str, data: bytes) -> None:
        with self._lock:
            self._memory[model_id] = data
            self._memory.move_to_end(model_id)
            while len(self._memory) > MAX_MODELS_IN_MEMORY:
                self._memory.popitem(last=False)

    def _lookup(self, model_id: str) -> bytes | None:
        with self._lock:
            data = self._memory.get(model_id)
        if data is None:
            data = self.cache.read(model_id)
            if data is not None:
                self._remember(model_id, data)
        return data

    def _progress(self, endpoint: str):
        last = [0]

        def check(offset: int, total: int) -> None:
            if offset < total and offset - last[0] < CHUNK_BYTES:   # spec/wire.md: only the last may be short
                raise ModelFetchError(f"{endpoint}: model reply: a chunk of {offset - last[0]} bytes, "
                                      f"not the {CHUNK_BYTES} asked, before the end of the file")
            last[0] = offset
        return check

    def _fetch(self, model_id: str, endpoint: str) -> None:
        try:
            path = fetch_model(self.ctx, endpoint, model_id, self.cache, self.upstream_curve,
                               progress=self._progress(endpoint))
            self._remember(model_id, path.read_bytes())
            self.stats["models_fetched"] += 1
            self.log(f"relay: cached model {model_id} from {endpoint}")
        except Exception as exc:  # noqa: BLE001 - a thread of its own: count and log, never die
            self.stats["fetch_errors"] += 1
            self.last_error = str(exc) if isinstance(exc, FacecastError) else f"{type(exc).__name__}: {exc}"
            now = time.monotonic()
            if now - self._last_log >= LOG_INTERVAL_S:      # a flood of bad ids is not a flood of lines
                self._last_log = now
                self.log(f"relay: {self.last_error}")
        finally:
            with self._lock:
                self._fetching.discard(model_id)

    def _want_model(self, stream_header: bytes, info: dict) -> None:
        try:
            model_id = StreamHeader.from_bytes(stream_header).model_id
        except BitstreamError:
            self.stats["unparsed_headers"] += 1     # forwarded as the spec says, but no fetch
            return
        if self._lookup(model_id) is not None:
            return
        endpoint = self.upstream_model_endpoint
        if endpoint is None:
            port = info.get("model_port", 0)
            if not port:
                return
            try:
                endpoint = f"tcp://{endpoint_host(self.upstream)}:{port}"
            except FacecastError as exc:            # e.g. an ipc:// upstream: no host to ask
                self.stats["fetch_errors"] += 1
                self.last_error = str(exc)
                return
        with self._lock:
            if model_id in self._fetching:
                return
            if len(self._fetching) >= MAX_FETCHES:
                self.stats["fetches_deferred"] += 1
                return
            self._fetching.add(model_id)
        threading.Thread(target=self._fetch, args=(model_id, endpoint), daemon=True,
                         name=f"relay-fetch-{model_id[:8]}").start()

    def forward(self, frames: list[bytes]) -> None:
        """One upstream message: dropped (counted) if malformed, else sent on; never raises."""
        try:
            self._forward(frames)
        except Exception as exc:  # noqa: BLE001 - drop, never die; counted apart from malformed
            self.stats["internal_errors"] += 1
            self.last_error = f"internal error: {type(exc).__name__}: {exc}"

    def _forward(self, frames: list[bytes]) -> None:
        try:
            msg = wire.parse_message(frames)
        except wire.WireError as exc:
            self.stats["malformed"] += 1
            self.last_error = str(exc)
            return
        env = msg.envelope
        if env.kind == wire.HEADER and msg.version == 1:
            self._want_model(msg.stream_header, msg.info)
            info = dict(msg.info, model_port=self.model_port)
            frames = wire.build_header_message(env, msg.stream_header, info)
        elif env.kind == wire.HEADER:
            # A version-2 HEADER may carry some of the info, or none: the session's counts.
            self._set_welcome(env.session, msg.stream_header, msg.info)
            self._want_model(msg.stream_header, dict(self._welcome_info))
            if msg.has_info:                        # receivers ask this relay for the model
                info = dict(msg.info, model_port=self.model_port)
                frames = wire.header_message(env.session, msg.stream_header, info, env.counter)
        elif env.kind == wire.END and msg.version == 2 and env.session == self._welcome_session:
            self._set_welcome(None, b"", {})        # that stream is over: joiners wait for the next
        self.pub.send_multipart(frames)
        if self.web is not None:
            self.web.forward(frames)
        self.stats["forwarded"] += 1

    def _set_welcome(self, session: int | None, stream_header: bytes, info: dict) -> None:
        """The welcome: this session's HEADER with all the info it has had (none: no welcome)."""
        if session != self._welcome_session:
            self._welcome_session, self._welcome_info = session, {}
        self._welcome_info.update(info)
        welcome = b"" if session is None else wire.header_message(
            session, stream_header, dict(self._welcome_info, model_port=self.model_port))[0]
        if welcome != self._welcome:
            self._welcome = welcome
            self.pub.setsockopt(zmq.XPUB_WELCOME_MSG, welcome)
            if self.web is not None:
                self.web.set_welcome(welcome)
            self.stats["welcomes"] += 1

    def _drop_subscriptions(self) -> None:
        """Read what subscribers sent the XPUB (their subscriptions), so it never piles up."""
        for _ in range(MAX_SUBSCRIPTIONS_PER_PASS):
            try:
                self.pub.recv(zmq.NOBLOCK)
            except zmq.Again:
                return
            self.stats["subscriptions"] += 1

    def run(self, stop: threading.Event | None = None, resubscribe_s: float = 2.0) -> dict:
        """Forward until ``stop``; ``resubscribe_s`` of upstream silence reopens the SUB socket
        (libzmq does not reconnect after dropping a peer for an oversized frame)."""
        poller = zmq.Poller()
        poller.register(self.sub, zmq.POLLIN)
        poller.register(self.models, zmq.POLLIN)
        poller.register(self.pub, zmq.POLLIN)
        last = time.monotonic()
        while stop is None or not stop.is_set():
            ready = dict(poller.poll(100))
            if self.sub not in ready and time.monotonic() - last > resubscribe_s:
                poller.unregister(self.sub)
                self.sub.close(0)
                self.sub = self._subscribe()
                poller.register(self.sub, zmq.POLLIN)
                self.stats["resubscribed"] += 1
                last = time.monotonic()
            if self.sub in ready:
                last = time.monotonic()
                for _ in range(1000):                  # drain, but let model requests in
                    try:
                        self.forward(self.sub.recv_multipart(zmq.NOBLOCK))
                    except zmq.Again:
                        break
            if self.pub in ready:
                self._drop_subscriptions()
            if self.models in ready:
                for _ in range(MAX_REQUESTS_PER_PASS):    # then forward again, and check stop
                    try:
                        frames = self.models.recv_multipart(zmq.NOBLOCK)
                    except zmq.Again:
                        break
                    if len(frames) >= 3 and frames[1] == b"":
                        self.models.send_multipart(frames[:2] + answer_request(frames[2:], self._lookup))
                        self.stats["model_requests"] += 1
        return dict(self.stats)

    def close(self) -> None:
        for s in (self.sub, self.pub, self.models):
            s.close(0)
