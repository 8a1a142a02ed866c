"""The player's loop on a virtual clock: the same Receiver and Timeline, no socket, no waiting.

``simulate`` sends a stream's wire messages at their send times (the publisher's
schedule: packets at their send time, aggregated by ``net/batch.py``'s ``Batcher`` for
up to ``max_delay_ms``, HEADERs as it sends them), delivers each after ``delay_s``
(minus the ones ``loss`` drops), and pops an output frame at each due time after
feeding every message that arrived by then, exactly as ``Player.run`` does in real time
(its jitter buffer lengthened by the aggregation delay, as the player's is). Benchmarks
measure concealment with it, deterministically, over whole corpora; the loopback
benchmarks check the live player agrees. ``version=1`` builds the old messages (one
packet each, a HEADER before every intra packet).
"""

from __future__ import annotations

import math

from facecast.net import wire
from facecast.net.batch import Batcher, timed_messages
from facecast.net.receiver import Receiver
from facecast.player.timeline import Sample, Timeline

__all__ = ["schedule", "simulate"]


def schedule(header, packets, session: int = 1, delay_s: float = 0.0005, max_delay_ms: int = 0,
             version: int = 2) -> list[tuple[float, list[bytes]]]:
    """(arrival time s, message frames) of a stream, in order (send times from Packet.send_time;
    the virtual wall clock starts at 0 ms)."""
    fps = float(header.rate)
    first = packets[0].pts
    if version == 1:
        return _schedule_v1(header, packets, session, delay_s, fps, first)
    batcher = Batcher(session, max_delay_ms)
    items = (((p.send_time - first) / fps, p, 0) for p in packets)
    return [(t + delay_s, m) for t, m in timed_messages(batcher, header.to_bytes(), {}, items)]


def _schedule_v1(header, packets, session, delay_s, fps, first):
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
             delay_s: float = 0.0005, max_delay_ms: int = 0, version: int = 2) -> tuple[list[Sample], dict]:
    """(output samples until the stream's last frame, receiver stats)."""
    clock = [0.0]
    receiver = Receiver(lambda h, info: model, loss, wall_ms=lambda: round(clock[0] * 1000))
    rate = float(header.rate)
    held = math.ceil(max_delay_ms * rate / 1000.0 - 1e-9) if version == 2 else 0
    timeline = Timeline(interpolator, rate, out_fps, jitter_frames + held, max_extrapolate)
    messages = schedule(header, packets, delay_s=delay_s, max_delay_ms=max_delay_ms, version=version)
    last_pts = packets[-1].pts + packets[-1].n_frames - 1
    samples, i = [], 0

    def feed(arrival, frames):
        clock[0] = arrival
        for got in receiver.handle(frames, arrival):
            timeline.add(got.session, got.frame, got.ready_us, arrival)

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
