"""The broadcast commands: ``facecast serve``, ``facecast relay``, ``facecast play``, ``facecast keygen``.

The wire is specified in spec/wire.md; the code is facecast/net/ (publisher,
relay, receiver, model delivery) and player/ (jitter buffer, rendering, sinks,
live view), with the interpolation plugins in plugins/interpolation.py.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path

from facecast.cli.args import frames_per_packet, interval_seconds, kbit_rate, number_in, positive_int, zmq_endpoint


_speed = number_in(0.1, 100, "a speed factor")


_fps = number_in(1, 240, "frames per second")


_port = number_in(0, 65535, "a TCP port (0: any free)", kind=int)


def duration_seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {text!r}")
    return value


def _loss(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a loss rate, got {text!r}") from None
    if not 0 <= value < 1:
        raise argparse.ArgumentTypeError(f"expected a loss rate in [0, 1), got {text!r}")
    return value


class _StopOnSignals:
    """SIGTERM and SIGINT set ``event`` (a clean stop: summaries printed, files closed) while in use.

    Every loop of serve, relay and play checks the event at least every 100 ms, so the
    command ends within a second and says so in one line (``said``). A second signal
    while stopping is the default action of that signal (SIGINT: "interrupted").
    """

    def __init__(self, command: str):
        self.command = command
        self.signal_name: str | None = None

    def _handle(self, signum, frame) -> None:
        if self.event.is_set():                       # a second signal: stop now
            signal.signal(signum, self.previous.get(signum, signal.SIG_DFL))
            signal.raise_signal(signum)
            return
        self.signal_name = signal.Signals(signum).name
        self.event.set()

    def __enter__(self) -> threading.Event:
        self.event = threading.Event()
        self.previous = {}
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                self.previous[sig] = signal.signal(sig, self._handle)
            except ValueError:          # not the main thread
                pass
        return self.event

    def __exit__(self, *exc) -> None:
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)

    def said(self) -> None:
        """The one line that says the command stopped on a signal (if it did)."""
        if self.signal_name:
            print(f"facecast: {self.command}: stopped by {self.signal_name}", file=sys.stderr, flush=True)


def _curve_options(p, server: bool, client: bool) -> None:
    if server:
        p.add_argument("--curve-secret", default=None,
                       help="CURVE: this server's secret key file (facecast keygen); encrypts and "
                            "authenticates what it binds")
        p.add_argument("--curve-clients", default=None,
                       help="CURVE: a folder of client public keys; only those may connect (default any)")
    if client:
        p.add_argument("--curve-server-key", default=None,
                       help="CURVE: the public key file of the one server to accept")
        p.add_argument("--curve-client-secret", default=None,
                       help="CURVE: this client's own secret key file (default: a fresh key pair)")


# ---------------------------------------------------------------- serve


def _stream_model(path, model, served):
    """The model a stream file is decoded with here: MODEL, or the codec model served in its
    place when the file was encoded with that one (``facecast encode CODEC_MODEL``)."""
    from facecast.codec.bitstream import read_stream

    header, _ = read_stream(path)
    if served.stands_for is not None and header.model_id == served.model_id:
        return served.load()
    return model


def _serve_source(args, model, stop, served):
    """The source SOURCE names: a stream file, a parameter file or corpus clip (encoded
    here), or video tracked live (a video file, a capture device, a URL)."""
    from facecast.net.publisher import VIDEO_SUFFIXES, encoded_source, stream_source, tracked_video_source
    from facecast.net.sources import source_kind
    from facecast.params import ParamFileError

    path = Path(args.input)
    tracked = source_kind(args.input) is not None or (path.suffix.lower() in VIDEO_SUFFIXES
                                                      and path.is_file())
    if tracked:
        import cv2

        cv2.setNumThreads(1)        # the live path on one thread, OpenCV's workers included
        return tracked_video_source(model, args.model, args.input, args.kbps or 2.0, args.intra,
                                    args.frames_per_packet, loop=args.loop, speed=args.speed,
                                    max_delay_s=args.max_delay, stop=stop)
    if not path.exists():
        raise ParamFileError(f"{path}: no such file or folder")
    if path.is_file() and path.read_bytes()[:4] == b"FCST":
        if args.kbps is not None:
            print(f"facecast: warning: {path} is a stream file, sent as encoded; --kbps ignored",
                  file=sys.stderr)
        return stream_source(path, _stream_model(path, model, served))
    if args.kbps is None:
        raise ParamFileError(f"{path}: a parameter file or corpus clip is encoded here: give --kbps")
    return encoded_source(model, path, args.kbps, args.intra, args.frames_per_packet, args.clip,
                          args.two_pass)


def _serve_audio(args, source):
    """The sound sent beside ``source`` (spec/wire.md "Audio"), or None: ``--audio-from``'s,
    else the source's own (a video file, or a corpus clip's video); never with --no-audio.
    A source without sound (a stream or parameter file, a device, a URL) sends none."""
    from facecast.net.audio import count_video_frames, file_audio
    from facecast.net.sources import source_kind

    if args.no_audio:
        return None
    path, periods = args.audio_from, source.periods
    if path is None:
        given = Path(args.input)
        if source.live is not None and source_kind(args.input) is None:
            path = given
        elif given.is_dir():
            from facecast.corpus.reader import open_corpus
            corpus = open_corpus(given)
            path = (corpus.clip(args.clip) if args.clip else corpus.clips[0]).video
    if path is None:
        return None
    if periods is None:                 # a tracked file: its passes are its frames
        periods = count_video_frames(path)
    feed = file_audio(path, periods, source.header.rate, args.audio_kbps, loop=args.loop)
    if feed is None and args.audio_from is not None:
        from facecast.net.sources import SourceError
        raise SourceError(f"--audio-from {args.audio_from}: no audio stream")
    return feed


def _tracking_summary(report: dict) -> str:
    return (f"facecast: serve: {report['frames']} frames tracked live, {report['fits_cut_short']} "
            f"fits cut short, {report['fits_skipped']} skipped, {report['frames_dropped']} dropped, "
            f"{report['frames_lost']} lost; capture to send p50 {report['lag_ms_p50']} ms, "
            f"p99 {report['lag_ms_p99']} ms, max {report['lag_ms_max']} ms")


def cmd_serve(args) -> int:
    from facecast.model.modelio import load_model
    from facecast.net.models import served_model
    from facecast.net.publisher import Publisher
    from facecast.net.sockets import load_curve
    from facecast.track.precompute import blas_threads

    model = load_model(args.model)
    curve = load_curve(args.curve_secret, None, args.curve_clients)
    signals = _StopOnSignals("serve")
    # One BLAS thread for the whole live process (the tracker's matrices, its fits, the
    # encoder): on a loaded machine a second thread waits for a core (README "Broadcast").
    with signals as stop, blas_threads(1):
        # What receivers fetch: the codec model (about a tenth of the file) unless --full-model.
        # The source is still made with the full model (the tracker needs its modes).
        served = served_model(model, args.model, full=args.full_model, plate_source=args.input)
        source = _serve_source(args, model, stop, served)
        try:
            source.audio = _serve_audio(args, source)
            pub = Publisher(served, args.bind, curve, args.model_bind, max_delay_ms=args.wire_delay)
            try:
                pub.web = _web_server(args, pub._lookup)     # --websocket: page, model, stream
                start = {"bound": pub.endpoint, "model_service": pub.model_endpoint,
                         "model_id": pub.model_id, "model_bytes": len(pub.model_bytes),
                         "model_served": served.how, "session": pub.session, "source": source.name,
                         "kbps": source.kbps, "periods": source.periods}
                if source.live is not None:
                    start.update(live=True, rate=str(source.header.rate),
                                 fitting=source.live.fitting, blas=source.live.blas)
                if pub.web is not None:
                    start["page"] = pub.web.url
                print(json.dumps(start), file=sys.stderr, flush=True)
                pub.stop_event = stop
                stats = pub.run(source, loop=args.loop, speed=args.speed, stop=stop,
                                warmup_s=args.warmup or 0.0)
                if pub.web is not None:
                    stats["web"] = dict(pub.web.stats)
            finally:
                if pub.web is not None:
                    pub.web.close()
                pub.close()
        finally:
            source.close()
    signals.said()
    if "tracking" in stats and not args.json:
        print(_tracking_summary(stats["tracking"]), file=sys.stderr)
    if args.json:
        print(json.dumps(stats))
    return 0


# ---------------------------------------------------------------- --websocket (serve, relay)


def _websocket_options(p, models: str) -> None:
    p.add_argument("--websocket", type=_port, default=None, metavar="PORT",
                   help=f"also serve the browser receiver on http://HOST:PORT/: the page, {models} "
                        "at /models/<id>, and the stream as WebSocket messages at /stream (0: any "
                        "free port; needs the extra 'web'; spec/wire.md \"WebSocket\")")
    p.add_argument("--websocket-host", default="127.0.0.1", metavar="HOST",
                   help="the interface --websocket listens on (default 127.0.0.1; 0.0.0.0: every one)")


def _web_server(args, models):
    """The web server --websocket asks for (None without it); WebError names the option."""
    if args.websocket is None:
        return None
    from facecast.web.server import WebServer

    return WebServer(args.websocket, args.websocket_host, models,
                     label=f"--websocket {args.websocket}")


# ---------------------------------------------------------------- relay


def cmd_relay(args) -> int:
    from facecast.net.relay import Relay
    from facecast.net.sockets import load_curve

    upstream = load_curve(args.curve_client_secret, args.curve_server_key, None)
    downstream = load_curve(args.curve_secret, None, args.curve_clients)
    relay = Relay(args.connect, args.bind, args.cache, upstream, downstream, args.model_bind,
                  args.model_endpoint, log=lambda text: print(f"facecast: {text}", file=sys.stderr))
    try:
        relay.web = _web_server(args, relay._lookup)      # --websocket: page, cached models, stream
    except BaseException:
        relay.close()
        raise
    started = {"bound": relay.endpoint, "model_service": relay.model_endpoint, "upstream": args.connect}
    if relay.web is not None:
        started["page"] = relay.web.url
    print(json.dumps(started), file=sys.stderr, flush=True)
    signals = _StopOnSignals("relay")
    try:
        with signals as stop:
            stats = relay.run(stop)
        if relay.web is not None:
            stats["web"] = dict(relay.web.stats)
    finally:
        if relay.web is not None:
            relay.web.close()
        relay.close()
    signals.said()
    if args.json:
        print(json.dumps(stats))
    return 0


# ---------------------------------------------------------------- play


def _output_requests(args) -> list[tuple[str, str | None, str]]:
    """(output name, ARG, the option as given) for every output asked for, in order.

    The old flags are outputs by name: ``-o -`` is ``raw``, ``-o PATH`` is
    ``mp4:PATH``, ``--view PORT`` is ``view:PORT``; then each ``--to NAME[:ARG]``.
    """
    from facecast.plugins.outputs import parse_output

    requests = []
    if args.output == "-":
        requests.append(("raw", None, "-o -"))
    elif args.output:
        requests.append(("mp4", args.output, f"-o {args.output}"))
    if args.view is not None:
        requests.append(("view", str(args.view), f"--view {args.view}"))
    for text in args.to or ():
        requests.append((*parse_output(text), f"--to {text}"))
    return requests


def _close_all(sinks) -> list[Exception]:
    errors = []
    for sink in sinks:
        try:
            sink.close()
        except Exception as exc:        # noqa: BLE001 (reported by the caller, after every sink closed)
            errors.append(exc)
    return errors


def _open_outputs(args) -> list:
    """The sinks of every output asked for; if one cannot open, those already open are closed."""
    from facecast.errors import PluginError
    from facecast.player.sinks import outputs
    from facecast.plugins.outputs import OutputContext

    requests = _output_requests(args)
    plugins = [(outputs.get(name), arg, option) for name, arg, option in requests]  # names first
    sinks = []
    try:
        for plugin, arg, option in plugins:
            sinks.append(plugin.open(arg, OutputContext(option=option)))
        on_stdout = [option for sink, (_, _, option) in zip(sinks, plugins)
                     if getattr(sink, "uses_stdout", False)]
        if len(on_stdout) > 1:
            raise PluginError(f"{' and '.join(on_stdout)}: only one output can write to standard output")
    except BaseException:
        _close_all(sinks)
        raise
    return sinks


def cmd_play(args) -> int:
    from facecast.net.receiver import LossModel
    from facecast.net.sockets import load_curve
    from facecast.player.playback import Player

    curve = load_curve(args.curve_client_secret, args.curve_server_key, None)
    loss = LossModel(args.simulate_loss, args.loss_burst, args.loss_seed) if args.simulate_loss else None
    player = Player(args.connect, args.model, args.cache, args.interp, args.jitter, args.fps,
                    args.size, curve, args.model_endpoint, loss, args.speed, renderer=args.renderer)
    sinks = _open_outputs(args)
    # Raw frames on stdout take it: the JSON summary goes to stderr instead.
    raw_out = any(getattr(sink, "uses_stdout", False) for sink in sinks)
    player.sinks = sinks
    signals = _StopOnSignals("play")
    try:
        with signals as stop:
            result = player.run(frames=args.frames, timeout_s=args.timeout, stop=stop)
    finally:
        errors = _close_all(sinks)
    signals.said()
    if errors:
        raise errors[0]
    if args.output and args.output != "-" and result["frames"]:
        result["output"] = args.output
    if player.last_frame is not None:
        h, w = player.last_frame.shape[:2]
        result["size"] = [w, h]
    text = json.dumps(result)
    if args.json:
        print(text, file=sys.stderr if raw_out else sys.stdout)
    else:
        print(f"facecast: {result['frames']} frames, {result['lost_packets']} packets lost, "
              f"{result['concealed_frames']} concealed, latency p50 {result['latency_ms_p50']} ms",
              file=sys.stderr)
    if result["frames"] == 0 and not signals.signal_name:
        from facecast.net.sockets import NetError
        raise NetError(f"{args.connect}: no frame received"
                       + (f" ({player.receiver.last_error})" if player.receiver.last_error else ""))
    return 0


# ---------------------------------------------------------------- keygen


def cmd_keygen(args) -> int:
    from facecast.net.sockets import write_key_pair

    public, secret = write_key_pair(args.folder, args.name)
    print(json.dumps({"public": str(public), "secret": str(secret)}))
    return 0


def _wire_delay(text: str) -> int:
    from facecast.net.wire import MAX_DELAY_MS
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected whole milliseconds, got {text!r}") from None
    if not 0 <= value <= MAX_DELAY_MS:
        raise argparse.ArgumentTypeError(f"expected 0..{MAX_DELAY_MS} milliseconds, got {text!r}")
    return value


def _size(text: str):
    from facecast.cli.args import frame_size as size
    return size(text)


_MODEL_BIND_HELP = ("endpoint of the model service, from which receivers lacking the model fetch "
                    "it (default: where --bind binds, on a free port: tcp://*:P serves it on every "
                    "interface, tcp://HOST:P on HOST's; receivers connect to the --bind host at the "
                    "port the stream header names, so one bound elsewhere needs their "
                    "--model-endpoint; spec/wire.md \"Model service\")")


def add_commands(subparsers) -> None:
    """Add ``serve``, ``relay``, ``play`` and ``keygen``."""
    p = subparsers.add_parser("serve", help="broadcast a stream in real time on a ZeroMQ PUB socket")
    p.add_argument("model", help="the model file the stream is made with (its codec model is served to "
                                 "receivers that lack it, unless --full-model)")
    p.add_argument("input", metavar="SOURCE",
                   help="a stream file (.fcs), a parameter file (.npz) or a corpus folder "
                        "(encoded here at --kbps); or video tracked live and encoded one-pass: a "
                        "video file (played at its own rate), a capture device /dev/videoN, or a "
                        "URL (rtsp://, http://, udp://, rtp://, ...)")
    p.add_argument("--bind", required=True, type=zmq_endpoint, help="endpoint to bind, e.g. tcp://127.0.0.1:5555 "
                                                 "(tcp://127.0.0.1:* picks a free port)")
    p.add_argument("--loop", action="store_true",
                   help="start again at the end, for ever (pts continue); an error for a capture "
                        "device or a live stream")
    p.add_argument("--kbps", type=kbit_rate, default=None,
                   help="rate for a parameter file or corpus clip (a tracked video: default 2)")
    p.add_argument("--max-delay", type=duration_seconds, default=0.1,
                   help="tracked video: a frame's fit ends at most this many seconds after its "
                        "capture, cut short or skipped if need be (counted; default 0.1)")
    p.add_argument("--wire-delay", type=_wire_delay, default=120, metavar="MS",
                   help="milliseconds a packet may wait to share a message with the next ones (wire "
                        "version 2, spec/wire.md \"Aggregation\"; 0: a message a packet; at most 1000; "
                        "default 120); receivers' latency grows by as much")
    p.add_argument("--intra", type=interval_seconds, default=0.5,
                   help="seconds between intra packets when encoding here (default 0.5; on lossy "
                        "links 0.04, every frame intra, with about twice the --kbps: "
                        "benchmarks/net_notes.md)")
    p.add_argument("--frames-per-packet", type=frames_per_packet, default=1,
                   help="frames per packet when encoding here (default 1: one frame of latency)")
    p.add_argument("--clip", default=None, help="which clip of a corpus folder (default the first)")
    p.add_argument("--two-pass", action="store_true",
                   help="plan the rate from the input itself (slower to start; default one-pass, live)")
    p.add_argument("--model-bind", default=None, type=zmq_endpoint, metavar="ENDPOINT",
                   help=_MODEL_BIND_HELP)
    p.add_argument("--full-model", action="store_true",
                   help="serve MODEL itself to receivers that lack it, not its codec model (by "
                        "default a full model's codec model, about a tenth of its size, is made once, kept "
                        "beside it as MODEL.codec.fcm, and named by the streams; README \"Broadcast\")")
    p.add_argument("--speed", type=_speed, default=1.0,
                   help="send this many times faster (tests; a video file plays faster, a live "
                        "source cannot)")
    p.add_argument("--warmup", type=duration_seconds, default=None,
                   help="seconds to wait (serving models) before the first packet")
    p.add_argument("--no-audio", action="store_true",
                   help="send no sound (by default a video file's or a corpus clip's sound goes "
                        "beside the face: Opus, 48 kHz mono; spec/wire.md \"Audio\")")
    p.add_argument("--audio-kbps", type=number_in(6, 128, "an Opus rate in kbit/s"), default=16.0,
                   help="the sound's Opus rate in kbit/s (default 16; 6..128)")
    p.add_argument("--audio-from", default=None, metavar="MEDIA",
                   help="take the sound from this media file (e.g. the video a stream file was "
                        "encoded from); sample 0 at its first video frame, pts 0 of the stream")
    p.add_argument("--json", action="store_true", help="print what was sent, as JSON, at the end")
    _curve_options(p, server=True, client=False)
    _websocket_options(p, "the codec model the stream names")
    p.set_defaults(func=cmd_serve)

    p = subparsers.add_parser("relay", help="forward a broadcast from one SUB to one PUB, serving models")
    p.add_argument("--connect", required=True, type=zmq_endpoint, help="upstream endpoint (a publisher or relay)")
    p.add_argument("--bind", required=True, type=zmq_endpoint, help="downstream endpoint to bind")
    p.add_argument("--cache", default=None, help="model cache folder (default ~/.cache/facecast/models)")
    p.add_argument("--model-bind", default=None, type=zmq_endpoint, metavar="ENDPOINT", help=_MODEL_BIND_HELP)
    p.add_argument("--model-endpoint", default=None, type=zmq_endpoint,
                   help="upstream model service (default: the upstream host, the port its HEADER names)")
    p.add_argument("--json", action="store_true", help="print counts as JSON at the end")
    _curve_options(p, server=True, client=True)
    _websocket_options(p, "the models in the relay's cache")
    p.set_defaults(func=cmd_relay)

    p = subparsers.add_parser("play", help="subscribe, decode and render the face live")
    p.add_argument("--connect", required=True, type=zmq_endpoint, help="a publisher's or relay's endpoint")
    p.add_argument("-o", "--output", default=None, help="an mp4 to write, or - for raw rgb24 frames "
                                                        "on stdout (size in the JSON)")
    p.add_argument("--frames", type=positive_int, default=None, help="stop after N frames")
    p.add_argument("--fps", type=_fps, default=None, help="output frame rate (default the stream's)")
    p.add_argument("--interp", default="linear",
                   help="interpolation plugin: hold | linear | cubic | catmull-rom | ... (default linear)")
    p.add_argument("--renderer", default="model",
                   help="renderer plugin: model | ... (default model; entry-point group facecast.renderers)")
    p.add_argument("--jitter", type=positive_int, default=3, help="jitter buffer in frames (default 3)")
    p.add_argument("--view", type=_port, default=None,
                   help="serve a live view on http://127.0.0.1:PORT/ (0: any free port)")
    p.add_argument("--to", action="append", default=None, metavar="NAME[:ARG]",
                   help="also send the frames to this output plugin, repeatable: mp4:PATH, "
                        "raw[:PATH] (- or none: stdout), view[:PORT], or an installed third-party "
                        "output (entry-point group facecast.outputs; README \"Plugins\")")
    p.add_argument("--json", action="store_true", help="print one JSON summary at the end")
    p.add_argument("--model", default=None, help="the model to use; a stream for another is refused")
    p.add_argument("--cache", default=None, help="model cache folder (default ~/.cache/facecast/models)")
    p.add_argument("--model-endpoint", default=None, type=zmq_endpoint, help="model service (default: from the stream)")
    p.add_argument("--size", type=_size, default=None,
                   help="canvas WxH in stream coordinates (default: a crop around the first face)")
    p.add_argument("--timeout", type=duration_seconds, default=None, help="stop after this many seconds")
    p.add_argument("--speed", type=_speed, default=1.0, help="run the display clock faster (tests)")
    p.add_argument("--simulate-loss", type=_loss, default=0.0,
                   help="drop this share of packets on arrival (measurements)")
    p.add_argument("--loss-burst", type=positive_int, default=1, help="simulated losses come in bursts of N")
    p.add_argument("--loss-seed", type=int, default=0)
    _curve_options(p, server=False, client=True)
    p.set_defaults(func=cmd_play)

    p = subparsers.add_parser("keygen", help="write a CURVE key pair (NAME.key, NAME.key_secret, "
                                             "the secret readable by its owner only)")
    p.add_argument("folder")
    p.add_argument("name")
    p.set_defaults(func=cmd_keygen)


def add_eval(eval_subparsers) -> None:
    """No ``facecast eval`` command of this area: the benchmarks measure the broadcast."""
