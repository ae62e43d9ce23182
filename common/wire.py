"""Decoded subscribers and queryables: the one way a service takes a payload off the wire.

DESIGN §3: every received payload is validated before use; a bad one is rejected with
a logged reason (and an error reply for a query), never acted on. These wrappers do
that once for every service: decode with the key's schema, count and log a rejection
(rate-limited: a flood of garbage must not flood the log), hand the decoded map to a
pure handler, and never let an exception escape into zenoh's callback thread, where it
would only be printed.

No zenoh import (the callbacks take zenoh's ``Sample`` / ``Query`` duck-typed), no numpy:
the board-side driver uses it too.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

from common.messages import MessageError, Schema, Tagged
from common.runtime import RateLimitedLog

Handler = Callable[[dict[str, Any]], None]
QueryHandler = Callable[[dict[str, Any]], dict[str, Any]]


class _Payload(Protocol):
    def to_bytes(self) -> bytes: ...


class Rejections:
    """Counts of rejected payloads by kind, with one rate-limited log line per kind."""

    def __init__(self, log: logging.Logger, period: float = 5.0) -> None:
        self.log = log
        self._rlog = RateLimitedLog(log, period)
        self._lock = threading.Lock()
        self.counts: dict[str, int] = {}

    def reject(self, kind: str, exc: Exception) -> None:
        with self._lock:
            n = self.counts[kind] = self.counts.get(kind, 0) + 1
        self._rlog.warning(kind, "rejected %s: %s (%d so far)", kind, exc, n)

    def failed(self, kind: str, exc: BaseException) -> None:
        """A handler raised on a valid payload: a bug here, said loudly but rate-limited."""
        with self._lock:
            key = f"{kind} (handler failed)"
            self.counts[key] = self.counts.get(key, 0) + 1
        self._rlog.error(f"{kind}-failed", "%s handler failed: %s: %s", kind,
                         type(exc).__name__, exc)

    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())


def _payload_bytes(p: _Payload | None) -> bytes | None:
    return None if p is None else p.to_bytes()


def on_message(schema: Schema | Tagged, handler: Handler, rejections: Rejections,
               kind: str | None = None) -> Callable[[Any], None]:
    """A subscriber callback: decode ``sample.payload`` with ``schema``, then ``handler(m)``.

    ``m["_rx"]`` is the monotonic time the sample arrived (for latency figures).
    """
    what = kind or schema.name

    def callback(sample: Any) -> None:
        rx = time.monotonic()
        try:
            m = schema.decode(_payload_bytes(sample.payload))
        except MessageError as exc:
            rejections.reject(what, exc)
            return
        m["_rx"] = rx
        try:
            handler(m)
        except MessageError as exc:  # valid by its schema, refused by the handler's rules
            rejections.reject(what, exc)
        except Exception as exc:  # noqa: BLE001 - never into zenoh's thread
            rejections.failed(what, exc)

    return callback


def answer(query: Any, request: Schema | Tagged, handler: QueryHandler,
           reply: Schema | Tagged, rejections: Rejections, kind: str | None = None,
           key: str | None = None) -> None:
    """Answer one query: decode the request, ``handler(req)`` → reply fields, encode with
    ``reply``; a bad request (or a handler's MessageError) gets an error reply whose text
    says what was wrong. ``key``: the concrete key to reply on (a query may use a
    wildcard, which is no valid reply key); default the query's own."""
    what = kind or request.name
    try:
        _answer(query, request, handler, reply, rejections, what, key)
    finally:
        # The querier gets its final "done" only when the query is dropped: a reference
        # kept by the caller (a loop variable, a queue) would hold its get() open.
        drop = getattr(query, "drop", None)
        if drop is not None:
            try:
                drop()
            except Exception as exc:  # noqa: BLE001 - dropped already, or the querier gone
                rejections.log.debug("%s query drop: %s", what, exc)


def _answer(query: Any, request: Schema | Tagged, handler: QueryHandler,
            reply: Schema | Tagged, rejections: Rejections, what: str,
            key: str | None) -> None:
    try:
        req = request.decode(_payload_bytes(query.payload))
        fields = handler(req)
    except MessageError as exc:
        rejections.reject(what, exc)
        _reply_err(query, str(exc), rejections.log)
        return
    except Exception as exc:  # noqa: BLE001 - answer rather than leave the querier hanging
        rejections.failed(what, exc)
        _reply_err(query, f"internal error: {type(exc).__name__}: {exc}", rejections.log)
        return
    try:
        data = reply.encode(**fields)
    except MessageError as exc:  # our reply breaks its own schema: a bug here
        rejections.failed(what, exc)
        _reply_err(query, f"internal error: reply: {exc}", rejections.log)
        return
    try:
        query.reply(query.key_expr if key is None else key, data)
    except Exception as exc:  # noqa: BLE001 - the querier may be gone
        rejections.log.debug("%s reply failed: %s", what, exc)


def on_query(request: Schema | Tagged, handler: QueryHandler, reply: Schema | Tagged,
             rejections: Rejections, kind: str | None = None,
             key: str | None = None) -> Callable[[Any], None]:
    """A queryable callback around :func:`answer` (for handlers that do not block)."""
    return lambda query: answer(query, request, handler, reply, rejections, kind, key)


def _reply_err(query: Any, text: str, log: logging.Logger) -> None:
    try:
        query.reply_err(text.encode())
    except Exception as exc:  # noqa: BLE001 - the querier may be gone
        log.debug("reply_err failed: %s", exc)
