"""``facecast label``: the labelling page, a web page on 127.0.0.1 for placing the 68 iBUG
points on a few frames of a new talker's recording.

The frames are chosen to span the recording's variety (``label_frames``); each shows the
best points to hand: the template in the detected face box at first and, once
``K_FIRST`` frames are done, the fit of a model of the frames done so far
(``label_predict``), so the labeller only corrects. Done frames are written at once as a
labels folder (``enrol.labels``: ``labelled.txt`` in the format of ``labelled-50.txt``,
and one iBUG ``.pts`` file per frame); the page's own state is ``session.json`` beside
them (``label_session``), so a reload, or a restart of the server, comes back to the
same frame with the same points.

HTTP interface (JSON bodies):

==================================  ==================================================
``GET /``                           the page
``GET /static/<file>``              its script and style
``GET /api/session``                the frames in page order, their states, counts, the
                                    frame on show, the model's state
``GET /api/frames/<id>``            one frame: size, state, points and where they came
                                    from (``saved``, ``predicted``, ``template``), whether
                                    a prediction is pending
``GET /api/frames/<id>/image``      the frame as JPEG
``POST /api/frames/<id>``           ``{"state": "draft"|"done"|"skip"|"todo", "points":
                                    [[x, y] * 68]}`` (points optional but for done)
``POST /api/current``               ``{"id": <id>}``: the frame on show (for resuming)
==================================  ==================================================

Points are image pixels counted from 0 at the centre of the top-left pixel (facecast's
convention; the .pts files add 1, as iBUG's do).

A hostile client can neither hang, crash nor exhaust the server: a POST body is at most
``MAX_BODY_BYTES`` (16,384; a frame's 68 points are about 1,700 bytes), a missing
``Content-Length`` is 411, a bad one 400, a larger one 413, all before a byte of it is
read; JSON deeper than ``MAX_JSON_DEPTH`` (8; the page's is 3) is 400 before parsing;
every socket read waits at most ``REQUEST_TIMEOUT`` (10 s) and a request must arrive
within ``REQUEST_DEADLINE`` (30 s); at most ``MAX_CONNECTIONS`` (64) are served at once,
more are 503; a frame id is a decimal below the number of frames (else 404); every field
of the wrong type, not finite or out of range (points beyond half the picture outside
it) is 400 naming the field; any other error is a 500 and one line on stderr, never a
traceback.
"""

from __future__ import annotations

import math
import re
import sys
import threading
from importlib import resources

import numpy as np

from facecast.enrol.label_frames import MAX_FRAMES, find_videos, frame_jpeg_path
from facecast.enrol.label_predict import K_FIRST, Predictor, template_points
from facecast.enrol.label_session import STATES, Session
from facecast.enrol.label_template import GROUPS
from facecast.enrol.labels import N_POINTS
from facecast.errors import FacecastError
from facecast.files import read_regular
from facecast.http import (BoundedServer, GuardedHandler, Refused, busy_reply, line_logger,
                           serve_in_background, show)

__all__ = [
    "MAX_BODY_BYTES",
    "MAX_CONNECTIONS",
    "MAX_JSON_DEPTH",
    "SUGGESTED_FRAMES",
    "LabelError",
    "Labelling",
    "make_server",
    "open_session",
    "serve",
    "serve_in_thread",
]

STATIC = {"label.html": "text/html; charset=utf-8", "label.js": "text/javascript; charset=utf-8",
          "label.css": "text/css; charset=utf-8"}
MAX_BODY_BYTES = 16384       # a POST body; 68 points as the page sends them are ~1,700 bytes
MAX_JSON_DEPTH = 8           # nesting of a body (the page's: object, list of points, point)
REQUEST_TIMEOUT = 10.0       # seconds any one socket read or write may wait
REQUEST_DEADLINE = 30.0      # seconds from the connection for the whole request to arrive
MAX_CONNECTIONS = 64         # connections served at once; more are answered 503
MAX_IMAGE_BYTES = 16 << 20   # a cached frame JPEG read back
DRAIN_SECONDS, DRAIN_BYTES = 1.0, 65536   # unread body discarded before closing (no RST)
SUGGESTED_FRAMES = 50        # the design paper's 50 labelled frames, shown as the goal
OUTSIDE = 0.5                # points may lie this fraction of the picture outside it

_FRAME = re.compile(r"^/api/frames/([0-9]{1,9})(/image)?$")


class LabelError(FacecastError, ValueError):
    """The labelling page cannot start (its port, its folder)."""


_log = line_logger("facecast label")
_Refused, _show = Refused, show          # the names this module's routes use


def check_points(value, width: int, height: int) -> np.ndarray:
    """``value`` as (68, 2) floats: 68 pairs of finite numbers, none far outside the picture,
    each rounded to 3 decimals."""
    if not isinstance(value, list) or len(value) != N_POINTS:
        raise _Refused(400, f"points: expected a list of {N_POINTS} [x, y] pairs, got "
                            f"{_show(value) if not isinstance(value, list) else f'{len(value)} items'}",
                       "points")
    out = np.empty((N_POINTS, 2))
    lo = (-OUTSIDE * width, -OUTSIDE * height)
    hi = ((1 + OUTSIDE) * width, (1 + OUTSIDE) * height)
    for i, pair in enumerate(value):
        if not isinstance(pair, list) or len(pair) != 2:
            raise _Refused(400, f"points[{i}]: expected [x, y], got {_show(pair)}", "points")
        for j, v in enumerate(pair):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise _Refused(400, f"points[{i}][{j}]: expected a finite number, got {_show(v)}",
                               "points")
            if not lo[j] <= v <= hi[j]:
                raise _Refused(400, f"points[{i}][{j}]: {v:g} lies too far outside the "
                                    f"{width}x{height} picture", "points")
            # Snapped to 1/1000 px, what the .pts files keep: the points the page's model
            # uses are then the labels saved, and a model rebuilt from them is the same
            # model, id and all (tests/test_label_page.py).
            out[i, j] = round(float(v), 3)
    return out


class Labelling:
    """What the server serves: a session and its predictor."""

    def __init__(self, session: Session, predictor: Predictor):
        self.session = session
        self.predictor = predictor

    def frame_view(self, i: int) -> dict:
        s, p = self.session, self.predictor
        c = s.candidates[i]
        state = s.state_of(i)
        width, height = s.size(i)
        prediction = p.prediction(i)
        template = template_points(s, i)
        if state.points is not None:
            points, source = state.points, "saved"
        elif prediction is not None:
            points, source = prediction.points, "predicted"
        else:
            points, source = template, "template"
        pending = source != "saved" and p.pending(i)
        return {"id": i, "clip": c.clip, "frame": c.frame, "width": width, "height": height,
                "position": s.order.index(i) + 1, "state": state.state,
                "points": np.round(points, 3).tolist(), "source": source, "pending": pending,
                "template": np.round(template, 3).tolist(),
                "model_frames": None if prediction is None else prediction.model_frames,
                "quality": None if prediction is None else round(prediction.quality, 3),
                "face_found": c.box is not None}

    def summary(self) -> dict:
        s = self.session
        with s.lock:
            frames = [{"id": i, "clip": s.candidates[i].clip, "frame": s.candidates[i].frame,
                       "state": s.state_of(i).state} for i in s.order]
            counts, current = s.counts(), s.current
        return {"frames": frames, "counts": counts, "current": current, "k": self.predictor.k,
                "suggested": SUGGESTED_FRAMES, "model": self.predictor.status(),
                "groups": [{"name": name, "kind": kind, "first": first, "last": last,
                            "closed": closed} for name, kind, first, last, closed in GROUPS]}


class Handler(GuardedHandler):
    server_version = "facecast-label/1"
    max_body_bytes, max_json_depth = MAX_BODY_BYTES, MAX_JSON_DEPTH
    request_timeout, request_deadline = REQUEST_TIMEOUT, REQUEST_DEADLINE
    drain_seconds, drain_bytes = DRAIN_SECONDS, DRAIN_BYTES
    log = staticmethod(_log)
    labelling: Labelling      # set on the subclass made by make_server

    def _frame_id(self, text: str) -> int:
        i = int(text)
        if not 0 <= i < len(self.labelling.session.candidates):
            raise _Refused(404, f"frame {i}: no such frame (there are "
                                f"{len(self.labelling.session.candidates)})", "id")
        return i

    # ------------------------------------------------------------ routes
    def do_GET(self):
        self._mark_get_body()
        self._guard(self._get)

    def do_HEAD(self):
        self.do_GET()

    def do_POST(self):
        self._guard(self._post)

    def _get(self):
        path = self.path.split("?", 1)[0]
        lab = self.labelling
        if path in ("/", "/index.html"):
            return self._static("label.html")
        if path.startswith("/static/"):
            return self._static(path[len("/static/"):])
        if path == "/api/session":
            return self._json(lab.summary())
        if path == "/favicon.ico":
            return self._send(204, b"", "image/x-icon")
        m = _FRAME.match(path)
        if m:
            i = self._frame_id(m.group(1))
            if m.group(2):
                return self._image(i)
            lab.predictor.want(i)
            return self._json(lab.frame_view(i))
        raise _Refused(404, f"{path[:100]}: not found")

    def _post(self):
        path = self.path.split("?", 1)[0]
        lab = self.labelling
        m = _FRAME.match(path)
        if path == "/api/current":
            body = self._body()
            value = body.get("id")
            if isinstance(value, bool) or not isinstance(value, int):
                raise _Refused(400, f"id: expected a frame id, got {_show(value)}", "id")
            if not 0 <= value < len(lab.session.candidates):
                raise _Refused(404, f"id: no frame {_show(value)}", "id")
            lab.session.set_current(value)
            lab.predictor.want(value)
            return self._json({"current": value})
        if m and not m.group(2):
            i = self._frame_id(m.group(1))
            body = self._body()
            state = body.get("state")
            if state not in STATES:
                raise _Refused(400, f"state: expected one of {', '.join(STATES)}, got {_show(state)}",
                               "state")
            points = body.get("points")
            if points is not None:
                points = check_points(points, *lab.session.size(i))
            elif state == "done" and lab.session.state_of(i).points is None:
                raise _Refused(400, "points: a frame is done only with its points", "points")
            was_done = lab.session.state_of(i).state == "done"
            lab.session.set_frame(i, state, points)
            if state == "done" or was_done:
                lab.predictor.changed()
            following = lab.session.next_todo(i)
            return self._json({"frame": lab.frame_view(i), "counts": lab.session.counts(),
                               "next": following})
        raise _Refused(404, f"{path[:100]}: not found")

    def _static(self, name: str) -> None:
        if name not in STATIC:
            raise _Refused(404, f"/static/{name[:100]}: not found")
        body = resources.files("facecast.enrol").joinpath("static", name).read_bytes()
        self._send(200, body, STATIC[name])

    def _image(self, i: int) -> None:
        s = self.labelling.session
        c = s.candidates[i]
        path = frame_jpeg_path(s.folder / "frames", c.clip, c.frame)
        try:
            data = read_regular(path, MAX_IMAGE_BYTES, "MAX_IMAGE_BYTES")
        except OSError as exc:
            raise _Refused(404, f"frame {i}: its picture {path.name} cannot be read "
                                f"({exc.strerror})") from None
        self._send(200, data, "image/jpeg")


_BUSY_REPLY = busy_reply()


class LabelServer(BoundedServer):
    def __init__(self, address, handler):
        super().__init__(address, handler, MAX_CONNECTIONS, _BUSY_REPLY, _log)
        self.stats.update({"refused": 0, "timed_out": 0, "dropped": 0})


def open_session(inputs, folder, max_frames: int = MAX_FRAMES, k: int = K_FIRST,
                 progress: bool = True) -> Labelling:
    """The labelling of ``inputs`` (video files and folders) into ``folder``, its
    predictor started."""
    videos = find_videos(inputs)
    session = Session.open(folder, videos, max_frames, progress)
    predictor = Predictor(session, k=k)
    predictor.start()
    return Labelling(session, predictor)


def make_server(labelling: Labelling, port: int, host: str = "127.0.0.1") -> LabelServer:
    """A server for ``labelling`` on ``host:port`` (0: any free port); not yet serving."""
    if host not in ("127.0.0.1", "localhost", "::1"):
        raise LabelError(f"host {host!r}: the labelling page serves on the loopback interface only")
    handler = type("LabelHandler", (Handler,), {"labelling": labelling})
    try:
        return LabelServer((host, port), handler)
    except OSError as exc:
        raise LabelError(f"--port {port}: cannot listen on {host}: {exc.strerror}") from None


def serve_in_thread(labelling: Labelling, port: int = 0) -> tuple[LabelServer, threading.Thread]:
    """Start serving in a daemon thread (tests); the port is ``server.server_port``."""
    server = make_server(labelling, port)
    return server, serve_in_background(server)


def serve(labelling: Labelling, port: int) -> None:
    server = make_server(labelling, port)
    counts = labelling.session.counts()
    print(f"labelling page on http://127.0.0.1:{server.server_port}/ ({counts['total']} frames "
          f"from {len(labelling.session.videos)} videos, {counts['done']} done; labels in "
          f"{labelling.session.folder}); Ctrl-C stops", file=sys.stderr, flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
        labelling.predictor.stop()
