"""``hexapod record FILE`` and ``hexapod replay FILE``: the wire messages in an MCAP file.

Recording subscribes to ``hexapod/**`` (or ``--key``) and writes every sample to one
MCAP file (https://mcap.dev): one channel per key, each with the JSON Schema of its
message from ``common.messages.json_schemas()`` (schema encoding ``jsonschema``), the
log time of its arrival (wall-clock ns, stepped by the monotonic clock so a clock
adjustment cannot tear the timeline), and the payload:

- ``msgpack`` (default): the bytes exactly as they crossed the wire (message encoding
  ``msgpack``, an MCAP well-known encoding). Lossless, what ``hexapod replay`` wants.
- ``--json``: each payload decoded and written as JSON (message encoding ``json``): what
  Foxglove and Lichtblick decode. They do not decode msgpack (their MCAP readers know
  json, protobuf, flatbuffer, ros1 and cdr), so a default recording opens there with its
  channels and schemas listed but no message contents. Replay re-packs JSON to msgpack.

Queries and replies (description, fk/ik, servo/owner, gait/control, sim/control) and
liveliness tokens are not samples of a subscriber and are not recorded.

Replay republishes every message of a recording on its key with the recorded spacing
(``--rate`` scales it), in log-time order. It leaves out the commands (``servo/cmd``,
``gait/goal``) unless ``--commands``, and refuses to publish a key whose publisher is
alive on the router (a live driver and a replayed servo/state would interleave two
robots) unless ``--force``; ``--robot NAME`` replays under another robot's name.
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import sys
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import zenoh

from common import messages as msg
from common.keys import PREFIX, is_name
from common.runtime import DEFAULT_CONNECT, setup_logging, stop_event

log = logging.getLogger("record")

ENCODINGS = ("msgpack", "json")
QUEUE_MAX = 200_000  # samples waiting for the writer; beyond, new ones are dropped (counted)
# Published keys (below hexapod/{robot}/) → the service that publishes them there.
PUBLISHERS: dict[str, str] = {
    "servo/state": "driver", "imu": "driver", "driver/status": "driver",
    "state": "monitor", "gait/status": "gait", "stabiliser/event": "stabiliser",
    "sim/truth": "sim",
}
# Keys that move the robot: replayed only when asked.
COMMANDS = frozenset({"servo/cmd", "gait/goal"})


def split_key(key: str) -> tuple[str, str] | None:
    """``hexapod/phantomx/servo/state`` → ``("phantomx", "servo/state")``; None elsewhere."""
    parts = key.split("/", 2)
    if len(parts) != 3 or parts[0] != PREFIX or not parts[1] or not parts[2]:
        return None
    return parts[1], parts[2]


def schema_of(key: str) -> msg.Schema | msg.Tagged | None:
    """The message schema of a published key (``servo/state`` → SERVO_STATE), if any."""
    parts = split_key(key)
    return msg.ALL.get(parts[1]) if parts is not None else None


def to_json(payload: bytes) -> bytes:
    """A msgpack payload as JSON text; ValueError if it has no JSON form."""
    obj = msg.unpack(payload)  # MessageError (a ValueError) on garbage
    try:
        return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode()
    except TypeError as exc:  # bytes, or a map key that is not a string
        raise ValueError(f"no JSON form: {exc}") from None


def from_json(data: bytes) -> bytes:
    return msg.pack(json.loads(data))


# --- writing --------------------------------------------------------------------------


@dataclass
class RecordStats:
    messages: int = 0
    keys: set[str] = field(default_factory=set)
    skipped: int = 0  # --json: payloads with no JSON form
    dropped: int = 0  # the writer fell behind


class McapRecorder:
    """Writes samples to an MCAP file: one channel per key, one schema per message kind."""

    def __init__(self, fh: IO[bytes], encoding: str = "msgpack",
                 metadata: dict[str, str] | None = None) -> None:
        from mcap.well_known import MessageEncoding, SchemaEncoding
        from mcap.writer import Writer

        if encoding not in ENCODINGS:
            raise ValueError(f"encoding: expected one of {ENCODINGS}, got {encoding!r}")
        self.encoding = encoding
        self._message_encoding = (MessageEncoding.MessagePack if encoding == "msgpack"
                                  else MessageEncoding.JSON)
        self._schema_encoding = SchemaEncoding.JSONSchema
        self._writer = Writer(fh)
        self._writer.start(profile="", library="hexapod-stabiliser record")
        if metadata:
            self._writer.add_metadata("hexapod", metadata)
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self.stats = RecordStats()

    def _schema_id(self, key: str) -> int:
        schema = schema_of(key)
        if schema is None:
            return 0  # no schema: a key outside the contract (still recorded)
        sid = self._schemas.get(schema.name)
        if sid is None:
            data = json.dumps(schema.json_schema(), ensure_ascii=False).encode()
            sid = self._schemas[schema.name] = self._writer.register_schema(
                schema.name, self._schema_encoding, data)
        return sid

    def _channel_id(self, key: str) -> int:
        cid = self._channels.get(key)
        if cid is None:
            parts = split_key(key)
            meta = {"robot": parts[0]} if parts is not None else {}
            cid = self._channels[key] = self._writer.register_channel(
                key, self._message_encoding, self._schema_id(key), meta)
        return cid

    def add(self, key: str, payload: bytes, log_time_ns: int) -> bool:
        """One sample; False if it was left out (``--json`` and no JSON form)."""
        data = payload
        if self.encoding == "json":
            try:
                data = to_json(payload)
            except ValueError as exc:
                self.stats.skipped += 1
                log.debug("%s: not recorded as JSON: %s", key, exc)
                return False
        channel = self._channel_id(key)
        self._writer.add_message(channel, log_time_ns, data, publish_time=log_time_ns,
                                 sequence=self.stats.messages)
        self.stats.messages += 1
        self.stats.keys.add(key)
        return True

    def finish(self) -> None:
        self._writer.finish()


class WallClock:
    """Nanoseconds since the epoch, advanced by the monotonic clock from one anchor."""

    def __init__(self) -> None:
        self._wall = time.time_ns()
        self._mono = time.monotonic_ns()

    def now(self) -> int:
        return self._wall + (time.monotonic_ns() - self._mono)


def record(session: Any, key_expr: str, fh: IO[bytes], encoding: str,
           stop: threading.Event, duration: float | None = None,
           metadata: dict[str, str] | None = None) -> RecordStats:
    """Record until ``stop`` (or ``duration`` s); the zenoh callback only enqueues."""
    rec = McapRecorder(fh, encoding, metadata)
    clock = WallClock()
    samples: queue.Queue[tuple[str, bytes, int]] = queue.Queue(maxsize=QUEUE_MAX)

    def on_sample(sample: Any) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            return
        try:
            samples.put_nowait((str(sample.key_expr), sample.payload.to_bytes(), clock.now()))
        except queue.Full:
            rec.stats.dropped += 1

    sub = session.declare_subscriber(key_expr, on_sample)
    print("record ready", flush=True)
    deadline = None if duration is None else time.monotonic() + duration
    try:
        while True:
            timeout = 0.2 if deadline is None else max(0.0, min(0.2, deadline - time.monotonic()))
            try:
                key, payload, t = samples.get(timeout=timeout)
            except queue.Empty:
                if stop.is_set() or (deadline is not None and time.monotonic() >= deadline):
                    break
                continue
            rec.add(key, payload, t)
            if stop.is_set() and samples.empty():
                break
    finally:
        sub.undeclare()
        while True:  # what arrived before the undeclare is written too
            try:
                key, payload, t = samples.get_nowait()
            except queue.Empty:
                break
            rec.add(key, payload, t)
        rec.finish()
    return rec.stats


# --- reading --------------------------------------------------------------------------


@dataclass(frozen=True)
class Recorded:
    log_time: int  # ns
    key: str
    payload: bytes  # msgpack, as it goes on the wire


def read_messages(path: str | Path) -> Iterator[Recorded]:
    """Every message of a recording in log-time order, as msgpack payloads."""
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for _schema, channel, message in reader.iter_messages(log_time_order=True):
            data = message.data
            if channel.message_encoding == "json":
                data = from_json(data)
            elif channel.message_encoding != "msgpack":
                raise ValueError(f"{path}: channel {channel.topic} has message encoding "
                                 f"{channel.message_encoding!r}: not a hexapod recording")
            yield Recorded(message.log_time, channel.topic, bytes(data))


def schedule(times_ns: Iterable[int], rate: float = 1.0) -> list[float]:
    """Send offsets (s from the start) that keep the recorded spacing, scaled by ``rate``."""
    if not rate > 0:
        raise ValueError(f"rate: expected a positive factor, got {rate}")
    times = list(times_ns)
    if not times:
        return []
    t0 = times[0]
    return [(t - t0) * 1e-9 / rate for t in times]


def rename(key: str, robot: str | None) -> str:
    if robot is None:
        return key
    parts = split_key(key)
    return key if parts is None else f"{PREFIX}/{robot}/{parts[1]}"


# --- the command line -------------------------------------------------------------------


def _session(args: argparse.Namespace, stop: threading.Event) -> Any:
    from common.session import open_session

    return open_session(connect=args.connect, config_file=args.zenoh_config, stop=stop)


def _common_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", default=None, action="append",
                   help=f"zenoh router endpoint (default {DEFAULT_CONNECT}); repeatable")
    p.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="a full zenoh JSON5 config instead of the loopback default")
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])


def main(argv: list[str] | None = None) -> int:
    """``hexapod record FILE``."""
    p = argparse.ArgumentParser(prog="hexapod record", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", metavar="FILE", help="the MCAP file to write (.mcap)")
    p.add_argument("--key", default=None, metavar="EXPR",
                   help=f"key expression to record (default {PREFIX}/**: every robot)")
    p.add_argument("--robot", default=None, metavar="NAME",
                   help=f"record only this robot's keys ({PREFIX}/NAME/**)")
    p.add_argument("--json", action="store_true",
                   help="messages as JSON (Foxglove / Lichtblick decode these; msgpack not)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after this long (default: at Ctrl-C / SIGTERM)")
    p.add_argument("--force", action="store_true", help="overwrite FILE if it exists")
    _common_flags(p)
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    setup_logging(args.log_level, "record")
    if args.duration is not None and not args.duration > 0:
        p.error("--duration: expected a positive number of seconds")
    if args.robot is not None:
        if args.key is not None:
            p.error("--robot and --key: give one of them")
        if not is_name(args.robot):
            p.error(f"--robot {args.robot!r}: only letters, digits, '_' and '-'")
        args.key = f"{PREFIX}/{args.robot}/**"
    elif args.key is None:
        args.key = f"{PREFIX}/**"
    path = Path(args.file)
    if path.exists() and not args.force:
        print(f"hexapod record: {path} exists (--force overwrites it)", file=sys.stderr)
        return 1
    stop = stop_event()
    session = _session(args, stop)
    from common.session import close_quietly

    encoding = "json" if args.json else "msgpack"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "wb") as fh:
            stats = record(session, args.key, fh, encoding, stop, args.duration,
                           {"key": args.key, "encoding": encoding,
                            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    finally:
        close_quietly(session)
    extra = "".join(f", {n} {what}" for n, what in ((stats.skipped, "without a JSON form "
                                                     "left out"),
                                                    (stats.dropped, "dropped (writer behind)"))
                    if n)
    print(f"record: {stats.messages} messages on {len(stats.keys)} keys → {path}{extra}",
          flush=True)
    return 0


def _live_publishers(session: Any, keys: set[str]) -> list[str]:
    """``robot/service`` of each live service that publishes one of ``keys`` itself."""
    wanted = {}
    for key in keys:
        parts = split_key(key)
        if parts is not None and parts[1] in PUBLISHERS:
            wanted[f"{PREFIX}/{parts[0]}/alive/{PUBLISHERS[parts[1]]}"] = parts
    live = []
    for token in sorted(wanted):
        if list(session.liveliness().get(token, timeout=2.0)):
            robot, _suffix = wanted[token]
            live.append(f"{robot}/{token.rsplit('/', 1)[1]}")
    return sorted(set(live))


def replay_main(argv: list[str] | None = None) -> int:
    """``hexapod replay FILE``."""
    p = argparse.ArgumentParser(prog="hexapod replay", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", metavar="FILE", help="an MCAP file written by hexapod record")
    p.add_argument("--rate", type=float, default=1.0,
                   help="time scale: 2 replays twice as fast (default 1, the original timing)")
    p.add_argument("--key", action="append", default=None, metavar="EXPR",
                   help="replay only keys matching this expression (repeatable)")
    p.add_argument("--robot", default=None, metavar="NAME",
                   help="publish under this robot's name instead of the recorded one")
    p.add_argument("--commands", action="store_true",
                   help="also replay servo/cmd and gait/goal (they move a robot)")
    p.add_argument("--force", action="store_true",
                   help="publish even where the key's own publisher is alive")
    _common_flags(p)
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    setup_logging(args.log_level, "replay")
    if not (0 < args.rate <= 1000):
        p.error("--rate: expected 0 < rate <= 1000")
    from common.session import close_quietly

    try:
        filters = [zenoh.KeyExpr(k) for k in args.key or [f"{PREFIX}/**"]]
    except zenoh.ZError as exc:
        p.error(f"--key: {exc}")
    try:
        recorded = list(read_messages(args.file))
    except (OSError, ValueError, msg.MessageError) as exc:
        print(f"hexapod replay: {args.file}: {exc}", file=sys.stderr)
        return 1
    except Exception as exc:  # noqa: BLE001 - mcap raises its own types on a bad file
        print(f"hexapod replay: {args.file}: not a readable MCAP file: {exc}", file=sys.stderr)
        return 1

    def wanted(key: str) -> bool:
        parts = split_key(key)
        if parts is not None and parts[1] in COMMANDS and not args.commands:
            return False
        return any(f.intersects(zenoh.KeyExpr(key)) for f in filters)

    chosen = [(r, rename(r.key, args.robot)) for r in recorded if wanted(r.key)]
    if not chosen:
        print(f"hexapod replay: nothing to replay in {args.file} (of {len(recorded)} "
              "messages)", file=sys.stderr)
        return 1
    stop = stop_event()
    session = _session(args, stop)
    try:
        if not args.force:
            live = _live_publishers(session, {k for _, k in chosen})
            if live:
                print(f"hexapod replay: {', '.join(live)} is alive and publishes these keys "
                      "itself; replay under another --robot, or --force", file=sys.stderr)
                return 1
        offsets = schedule([r.log_time for r, _ in chosen], args.rate)
        pubs: dict[str, Any] = {}
        print(f"replay ready: {len(chosen)} messages over {offsets[-1]:.1f} s", flush=True)
        t0 = time.monotonic()
        sent = 0
        for (r, key), offset in zip(chosen, offsets, strict=True):
            delay = t0 + offset - time.monotonic()
            if delay > 0 and stop.wait(delay):
                break
            if stop.is_set():
                break
            pub = pubs.get(key)
            if pub is None:
                pub = pubs[key] = session.declare_publisher(
                    key, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
            pub.put(r.payload)
            sent += 1
        for pub in pubs.values():
            pub.undeclare()
    finally:
        close_quietly(session)
    print(f"replay: {sent} of {len(chosen)} messages on {len(pubs)} keys", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
