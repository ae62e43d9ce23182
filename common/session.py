"""Zenoh session set-up (DESIGN.md §2): one router on the laptop, every service a client.

The one module of ``common`` that imports zenoh. The one-box default is loopback,
multicast scouting off, and a short transport lease so a frozen host or a pulled
cable is noticed in about a second through liveliness tokens.

A client waits for its router as long as it takes (``connect/timeout_ms = -1``), but
never silently and never deaf: :func:`open_session` says "waiting for the router at
EP" after a second and every few seconds after that, and gives up on a stop event
(SIGINT / SIGTERM) or a deadline.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
LEASE_MS = 1000
WAIT_NOTICE_S = 1.0   # first "waiting for the router" line
WAIT_REPEAT_S = 5.0   # then one every this many seconds
_POLL_S = 0.05        # how often the wait looks at the stop event

log = logging.getLogger(__name__)


def make_config(
    mode: str = "client",
    connect: list[str] | str | None = None,
    listen: list[str] | str | None = None,
    config_file: str | Path | None = None,
) -> zenoh.Config:
    """A zenoh config: from ``config_file`` (JSON5) if given, else the loopback default.

    ``connect`` / ``listen`` override the file's endpoints when given.
    """
    if mode not in ("client", "router", "peer"):
        raise ValueError(f"zenoh mode {mode!r}: expected client, router or peer")
    if config_file is not None:
        path = Path(config_file)
        if not path.is_file():
            raise FileNotFoundError(f"zenoh config file not found: {path}")
        conf = zenoh.Config.from_file(str(path))
    else:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(mode))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("transport/link/tx/lease", str(LEASE_MS))
        conf.insert_json5("transport/link/tx/keep_alive", "4")
        if mode == "client" and connect is None:
            connect = DEFAULT_ENDPOINT
        if mode == "router" and listen is None:
            listen = DEFAULT_ENDPOINT
    if connect is not None:
        eps = [connect] if isinstance(connect, str) else list(connect)
        conf.insert_json5("connect/endpoints", json.dumps(eps))
        if mode == "client":
            # A client keeps retrying its router rather than giving up at start-up.
            conf.insert_json5("connect/timeout_ms", "-1")
    if listen is not None:
        eps = [listen] if isinstance(listen, str) else list(listen)
        conf.insert_json5("listen/endpoints", json.dumps(eps))
    return conf


class SessionAborted(SystemExit):
    """The session was not opened: stopped (signal) or out of time before the router
    answered. A ``SystemExit``, so a service that does not catch it exits with ``code``
    through its ``finally`` blocks, and ``except Exception`` does not swallow it."""

    def __init__(self, reason: str, code: int) -> None:
        super().__init__(code)
        self.reason = reason

    def __str__(self) -> str:
        return self.reason


def config_mode(conf: zenoh.Config) -> str:
    mode = json.loads(conf.get_json("mode"))
    return mode if isinstance(mode, str) else "peer"  # zenoh's default mode


def config_endpoints(conf: zenoh.Config, what: str = "connect") -> list[str]:
    """The endpoints a config connects to (or listens on), for messages."""
    eps = json.loads(conf.get_json(f"{what}/endpoints"))
    if isinstance(eps, dict):  # per-mode endpoints: {router: [...], peer: [...], ...}
        eps = eps.get(config_mode(conf)) or [e for v in eps.values() for e in v]
    return [str(e) for e in eps or []]


def open_session(
    connect: list[str] | str | None = None,
    config_file: str | Path | None = None,
    mode: str = "client",
    listen: list[str] | str | None = None,
    *,
    stop: threading.Event | None = None,
    timeout: float | None = None,
) -> zenoh.Session:
    """Open a zenoh session; a client waits for its router (see the module docstring).

    Raises :class:`SessionAborted` when ``stop`` is set (exit code 0: a requested
    stop) or ``timeout`` seconds pass (exit code 1) before the router answers, and
    re-raises what ``zenoh.open`` raised (a bad config, a refused login).
    """
    zenoh.try_init_log_from_env()
    conf = make_config(mode=mode, connect=connect, listen=listen, config_file=config_file)
    if config_mode(conf) == "router":
        return zenoh.open(conf)  # listens at once; nothing to wait for
    return _open_waiting(conf, stop, timeout)


def _aborted(reason: str, code: int) -> SessionAborted:
    log.warning("%s", reason)  # a service that lets it end the process says why
    return SessionAborted(reason, code)


def _open_waiting(conf: zenoh.Config, stop: threading.Event | None,
                  timeout: float | None) -> zenoh.Session:
    """``zenoh.open`` on a worker thread, waited for here.

    ``zenoh.open`` cannot be cancelled, and while it blocks in the main thread Python
    runs no signal handler. So it runs on a daemon thread (it releases the GIL) and
    this thread keeps watching ``stop`` and the clock. On giving up, the worker is
    abandoned: if the router comes later it closes the session it got, and at exit
    the interpreter does not wait for it (daemon), so the process ends cleanly.
    """
    where = ", ".join(config_endpoints(conf)) or "(no endpoint configured)"
    lock = threading.Lock()
    done = threading.Event()
    box: dict[str, object] = {}

    def worker() -> None:
        try:
            session = zenoh.open(conf)
        except BaseException as exc:  # noqa: BLE001 - handed to the waiting thread
            with lock:
                box["error"] = exc
                done.set()
            return
        with lock:
            abandoned = box.get("abandoned", False)
            box["session"] = session
            done.set()
        if abandoned:
            close_quietly(session)

    threading.Thread(target=worker, name="zenoh-open", daemon=True).start()
    t0 = time.monotonic()
    next_notice = t0 + WAIT_NOTICE_S
    waited = False
    try:
        while not done.wait(_POLL_S):
            now = time.monotonic()
            if stop is not None and stop.is_set():
                raise _aborted(f"stopped while waiting for the router at {where}", 0)
            if timeout is not None and now - t0 >= timeout:
                raise _aborted(f"no router at {where} within {timeout:g} s", 1)
            if now >= next_notice:
                log.warning("waiting for the router at %s (%.0f s)", where, now - t0)
                next_notice = now + WAIT_REPEAT_S
                waited = True
    except BaseException:  # a stop, a deadline or KeyboardInterrupt: abandon the worker
        with lock:
            box["abandoned"] = True
            late = box.get("session")
        if isinstance(late, zenoh.Session):  # opened just as we gave up
            close_quietly(late)
        raise
    if "error" in box:
        raise box["error"]  # type: ignore[misc]
    if waited:
        log.info("connected to the router at %s after %.1f s", where, time.monotonic() - t0)
    return box["session"]  # type: ignore[return-value]


# zenoh's own close gives up after about 10 s (a link mid-reconnect, a frozen peer),
# which is as long as a launcher waits before it kills a service. A service that is
# stopping has nothing left to say: it waits this long, then exits without it (the
# router drops the session when its lease runs out).
CLOSE_TIMEOUT_S = 3.0


def close_quietly(session: zenoh.Session | None, timeout: float = CLOSE_TIMEOUT_S) -> bool:
    """Close a session within ``timeout`` seconds; True if it closed.

    ``close`` can raise if a peer is frozen (API-NOTES) and can block: it runs on a
    daemon thread, which is left behind (still holding the session, so the interpreter's
    exit does not drop it and block again) if it does not finish in time.
    """
    if session is None:
        return True
    done = threading.Event()

    def close() -> None:
        try:
            session.close()
        except Exception as exc:  # noqa: BLE001 - shutting down anyway
            log.debug("zenoh session close: %s", exc)
        done.set()

    threading.Thread(target=close, name="zenoh-close", daemon=True).start()
    if done.wait(timeout):
        return True
    log.warning("the zenoh session did not close within %g s; leaving it to its lease",
                timeout)
    return False


def reply_error(query: zenoh.Query, text: str) -> None:
    """Answer a query with an error whose payload is the UTF-8 text of what was wrong."""
    try:
        query.reply_err(text.encode())
    except Exception as exc:  # noqa: BLE001 - the querier may be gone
        log.debug("reply_err failed: %s", exc)


def query_payload(query: zenoh.Query) -> bytes | None:
    p = query.payload
    return None if p is None else p.to_bytes()
