"""The player's loop on a virtual clock: the same Receiver and Timeline, no socket, no waiting.

``simulate`` sends a stream's wire messages at their send times (the publisher's
schedule: a HEADER before each intra packet), delivers each after ``delay_s``
(minus the ones ``loss`` drops), and pops an output frame at each due time
after feeding every message that arrived by then, exactly as ``Player.run``
does in real time. Benchmarks measure concealment with it, deterministically,
over whole corpora; the loopback benchmarks check the live player agrees.
"""

from __future__ import annotations

from facecast.net import wire
from facecast.net.receiver import Receiver
from facecast.player.timeline import Sample, Timeline

__all__ = ["simulate", "schedule"]


def schedule(header, packets, session: int = 1, delay_s: float = 0.0005) -> list[tuple[float, list[bytes]]]:
    """(arrival time s, message frames) of a stream, in order (send times from Packet.send_time)."""
    fps = float(header.rate)
    first = packets[0].pts
    out = []
    for k, p in enumerate(packets):
        t = (p.send_time - first) / fps + delay_s
        us = int(t * 1e6)
        if p.intra:
            out.append((t, wire.build_header_message(wire.Envelope(wire.HEADER, session, k, us),
                                                     header.to_bytes(), {})))
        out.append((t, wire.build_packet_message(wire.Envelope(wire.PACKET, session, k, us), bytes(p))))
    return out


def simulate(header, packets, model, interpolator, loss=None, jitter_frames: int = 3,
             out_fps: float | None = None, max_extrapolate: float = 2.0,
             delay_s: float = 0.0005) -> tuple[list[Sample], dict]:
    """(output samples until the stream's last frame, receiver stats)."""
    receiver = Receiver(lambda h, info: model, loss)
    timeline = Timeline(interpolator, float(header.rate), out_fps, jitter_frames, max_extrapolate)
    messages = schedule(header, packets, delay_s=delay_s)
    last_pts = packets[-1].pts + packets[-1].n_frames - 1
    samples, i = [], 0

    def feed(arrival, frames):
        for got in receiver.handle(frames, arrival):
            timeline.add(got.session, got.frame, got.send_us, arrival)

    while True:
        due = timeline.due_time()
        if due is None:
            if i >= len(messages):
                break
            feed(*messages[i])
            i += 1
            continue
        while i < len(messages) and messages[i][0] <= due:
            feed(*messages[i])
            i += 1
        sample = timeline.pop()
        samples.append(sample)
        if sample.stream_time >= last_pts:
            break
    return samples, receiver.stats
