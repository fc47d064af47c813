"""The bag player and the command line of :mod:`pipeline.live.zenoh_io`: a ROS 2 bag's raw CDR
payloads put on the exact rmw_zenoh keys at the bag's pace (:func:`publish_bag`, a stand-in robot
for tests and demos), and ``echo``, which prints what arrives.

``python -m pipeline.live.zenoh_io publish BAG --listen tcp/127.0.0.1:7447 [--rate R]`` (or
``python -m pipeline.live.zenoh_publish ...``) plays a bag; ``... echo --connect
tcp/127.0.0.1:7447`` prints the rates of what arrives, errors, and the publish-to-callback latency
from the attachments' send times.
"""

from __future__ import annotations

import math
import os
import sys
import threading
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.errors import PipelineError
from pipeline.robot.session import Session
from pipeline.live.ros2_messages import KINDS
from pipeline.live.zenoh_io import KeyExpressions, ZenohSource, encode_attachment, open_session, publisher_keys

def _matched(publisher) -> bool:
    # eclipse-zenoh 1.10's stub says bool, but the property is a MatchingStatus object, which is
    # always truthy: the answer is its .matching.
    status = publisher.matching_status
    return bool(getattr(status, "matching", status))


@dataclass
class PublishReport:
    messages: dict[str, int] = field(default_factory=dict)  # by topic
    seconds: float = 0.0  # wall time of the playback (after the wait for subscribers)
    bag_seconds: float = 0.0  # bag time played
    max_late_s: float = 0.0  # the most a put was behind its schedule
    stopped: bool = False  # by stop_event


def publish_bag(bag: str | Path, keys: Mapping[str, str] | None = None, rate: float = 1.0, *,
                listen: Iterable[str] = (), connect: Iterable[str] = (), mode: str = "peer",
                duration: float | None = None, stop_event: threading.Event | None = None,
                wait_for_subscribers: float | None = None, session: Session | None = None, domain: int = 0,
                express: bool = True) -> PublishReport:
    """Play a ROS 2 bag's raw CDR payloads on Zenoh (an MCAP file, or a rosbag2 folder's files in
    order), paced by the bag's log times (``rate``
    2.0 plays twice as fast, ``math.inf`` as fast as possible), each put with an rmw_zenoh
    attachment (sequence from 1, send time, a random GID per topic).

    ``keys``: bag topic -> exact key (default ``publisher_keys(session, domain)``: the session's
    three topics; a topic not in the bag is skipped). ``wait_for_subscribers``: seconds to wait
    until every key has a matching subscriber before the first put (PipelineError if not); None
    starts at once. ``duration``: seconds of bag time to play. ``stop_event`` ends the playback
    early. Puts block rather than drop when the network is congested (a test wants every sample).
    """
    import zenoh

    from pipeline.sources import bag_storage

    bag = Path(bag)
    if not (rate > 0):
        raise PipelineError(f"option --rate: {rate} is not a positive number")
    if duration is not None and not duration > 0:
        raise PipelineError(f"option --duration: {duration} is not a positive number of seconds")
    if not bag.exists():
        raise PipelineError(f"{bag}: no such bag")
    keys = dict(keys) if keys is not None else publisher_keys(session, domain)
    stored = bag_storage.Bag(bag)  # any storage and compression: the payloads go out as recorded
    zs = None
    report = PublishReport()
    try:
        present = set(stored.topics)
        topics = [t for t in keys if t in present]
        if not topics:
            raise PipelineError(f"{bag}: none of the topics {', '.join(keys)} is in the bag "
                                f"(topics: {', '.join(sorted(present)) or 'none'})")
        zs = open_session(mode, connect, listen)
        publishers = {t: zs.declare_publisher(keys[t], congestion_control=zenoh.CongestionControl.BLOCK,
                                              express=express) for t in topics}
        gids = {t: os.urandom(16) for t in topics}
        seqs = dict.fromkeys(topics, 0)
        report.messages = dict.fromkeys(topics, 0)
        if wait_for_subscribers is not None:
            deadline = time.monotonic() + wait_for_subscribers
            while not all(_matched(p) for p in publishers.values()):
                if stop_event is not None and stop_event.is_set():
                    report.stopped = True
                    return report
                if time.monotonic() > deadline:
                    waiting = [keys[t] for t, p in publishers.items() if not _matched(p)]
                    raise PipelineError(f"zenoh: no subscriber for {', '.join(waiting)} within {wait_for_subscribers:g} s")
                time.sleep(0.002)
        first_log = None
        t0 = time.monotonic()
        pace = not math.isinf(rate)
        for message in stored.messages(topics):
            if first_log is None:
                first_log, t0 = message.log_time, time.monotonic()
            bag_t = (message.log_time - first_log) / 1e9
            if duration is not None and bag_t > duration:
                break
            if pace:
                late = time.monotonic() - (t0 + bag_t / rate)
                if late < 0:
                    if stop_event is not None:
                        if stop_event.wait(-late):
                            report.stopped = True
                            break
                    else:
                        time.sleep(-late)
                elif late > report.max_late_s:
                    report.max_late_s = late
            if stop_event is not None and stop_event.is_set():
                report.stopped = True
                break
            topic = message.topic
            seqs[topic] += 1
            publishers[topic].put(message.data, attachment=encode_attachment(seqs[topic], time.time_ns(), gids[topic]))
            report.messages[topic] += 1
            report.bag_seconds = bag_t
        report.seconds = time.monotonic() - t0
        for p in publishers.values():
            p.undeclare()
        return report
    finally:
        stored.close()
        if zs is not None:
            zs.close()


# -- command line ---------------------------------------------------------------------------------


def _echo(args) -> int:
    t_end = time.monotonic() + args.seconds if args.seconds else math.inf
    src = ZenohSource(KeyExpressions.from_session(Session(), args.domain), connect=args.connect, listen=args.listen,
                      mode=args.mode, record_transit=True)
    last = {}

    def on_sample(kind, stamp_ns, values, arrival_ns):
        last[kind] = values

    with src.start(on_sample):
        before = dict(src.received)
        try:
            while time.monotonic() < t_end:
                time.sleep(min(1.0, max(0.0, t_end - time.monotonic())))
                now = dict(src.received)
                rates = ", ".join(f"{k} {now[k] - before[k]}/s" for k in KINDS)
                print(f"{rates}; errors {src.errors}; missed {sum(src.missed.values())}", flush=True)
                before = now
        except KeyboardInterrupt:
            pass
    for kind in KINDS:
        t = np.array(src.transit_ns[kind], dtype=float) / 1e3
        if len(t):
            print(f"{kind}: {src.received[kind]} samples, publish-to-callback latency p50 {np.percentile(t, 50):.0f} us, "
                  f"p99 {np.percentile(t, 99):.0f} us, max {t.max():.0f} us")
    if src.first_error:
        print(f"first error: {src.first_error}")
    return 0


def main(argv: list[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(prog="python -m pipeline.live.zenoh_io",
                                     description="ROS 2 robot topics over Zenoh (rmw_zenoh key expressions), without ROS")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in ("publish", "echo"):
        p = sub.add_parser(name, help="play a ROS 2 MCAP bag on Zenoh" if name == "publish"
                           else "print the rates of what arrives, and the latency")
        if name == "publish":
            p.add_argument("bag", type=Path, help="a ROS 2 MCAP bag or rosbag2 folder")
            p.add_argument("--rate", type=float, default=1.0, help="playback speed (2 = twice as fast; inf: at once)")
            p.add_argument("--duration", type=float, default=None, help="seconds of bag time to play")
            p.add_argument("--wait", type=float, default=None,
                           help="seconds to wait for a subscriber on every topic before playing")
            p.add_argument("--domain", type=int, default=0, help="ROS_DOMAIN_ID of the keys (default 0)")
        else:
            p.add_argument("--seconds", type=float, default=0.0, help="stop after this long (default: never)")
            p.add_argument("--domain", type=int, default=None, help="only this ROS_DOMAIN_ID (default: any)")
        p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="e.g. tcp/127.0.0.1:7447")
        p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="e.g. tcp/127.0.0.1:7447")
        p.add_argument("--mode", choices=("peer", "client"), default="peer")
    args = parser.parse_args(argv)
    try:
        if args.command == "echo":
            return _echo(args)
        report = publish_bag(args.bag, rate=args.rate, listen=args.listen, connect=args.connect, mode=args.mode,
                             duration=args.duration, wait_for_subscribers=args.wait, domain=args.domain)
        total = sum(report.messages.values())
        print(f"published {total} messages ({', '.join(f'{t} {n}' for t, n in report.messages.items())}) "
              f"in {report.seconds:.2f} s; at most {report.max_late_s * 1e3:.1f} ms behind schedule", flush=True)
        return 0
    except PipelineError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
