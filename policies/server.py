"""A policy served over zenoh, so the model can run on a GPU host and the robot PC asks it.

Key space ``adaptor/policy/<name>/…``:

* ``…/infer`` (queryable): request = msgpack map of numpy arrays (whatever the policy takes:
  state, intent tokens and mask, images); reply = ``{"actions": (H, D) array, "timings":
  {"decode_ms", "infer_ms"}}`` (the client adds ``round_trip_ms``); a request that does not decode or that the
  policy rejects gets an error reply with the reason (counted, and the server goes on);
* ``…/meta`` (queryable): the model's metadata (config, action layout, normalisation...).

:class:`RemotePolicy` is the client, a drop-in for a local policy function.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import zenoh

from .transport import ProtocolError, pack, unpack

__all__ = ["PolicyServer", "RemotePolicy", "RemotePolicyError"]

_log = logging.getLogger(__name__)

InferFn = Callable[[dict[str, np.ndarray]], np.ndarray]


class RemotePolicyError(RuntimeError):
    """The server replied with an error, or did not reply in time."""


class PolicyServer:
    """Serves ``infer`` (inputs -> action chunk) and ``metadata`` on ``adaptor/policy/<name>``.

    Args:
        session: an open zenoh session (see :func:`policies.transport.peer_config`).
        name: the policy's name in the key space.
        infer: the policy; raising ValueError means a bad request (an error reply).
        metadata: what ``…/meta`` returns (JSON-able values and arrays).
    """

    def __init__(self, session: zenoh.Session, name: str, infer: InferFn, metadata: Mapping[str, Any]) -> None:
        self.key = f"adaptor/policy/{name}"
        self.infer = infer
        self.metadata = dict(metadata)
        self.requests = 0
        self.errors = 0
        self._lock = threading.Lock()  # one inference at a time (a model is not re-entrant)
        self._infer_q = session.declare_queryable(f"{self.key}/infer", self._on_infer)
        self._meta_q = session.declare_queryable(f"{self.key}/meta", self._on_meta)

    def _on_meta(self, query: zenoh.Query) -> None:
        query.reply(query.key_expr, pack(self.metadata))

    def _on_infer(self, query: zenoh.Query) -> None:
        self.requests += 1
        t0 = time.perf_counter()
        try:
            payload = query.payload
            if payload is None:
                raise ProtocolError("empty request")
            inputs = unpack(payload.to_bytes())
            if not isinstance(inputs, dict):
                raise ProtocolError(f"expected a map of arrays, got {type(inputs).__name__}")
            t1 = time.perf_counter()
            with self._lock:
                actions = np.asarray(self.infer(inputs))
            t2 = time.perf_counter()
            reply = {"actions": actions, "timings": {"decode_ms": (t1 - t0) * 1e3, "infer_ms": (t2 - t1) * 1e3}}
            query.reply(query.key_expr, pack(reply))
        except (ProtocolError, ValueError, KeyError, TypeError) as err:
            self.errors += 1
            _log.warning("policy server %s: bad request (%d so far): %s", self.key, self.errors, err)
            query.reply_err(pack({"error": f"{type(err).__name__}: {err}"}))

    def close(self) -> None:
        self._infer_q.undeclare()
        self._meta_q.undeclare()


class RemotePolicy:
    """Client of a :class:`PolicyServer`: ``policy(inputs) -> actions``.

    Args:
        session: an open zenoh session connected to the server's.
        name: the server's policy name.
        timeout_s: how long one request may take [s].
    """

    def __init__(self, session: zenoh.Session, name: str, timeout_s: float = 1.0) -> None:
        self.session = session
        self.key = f"adaptor/policy/{name}"
        self.timeout_s = timeout_s
        self.last_timings: dict[str, float] = {}

    def _get(self, key: str, payload: bytes | None = None) -> Any:
        t0 = time.monotonic()
        replies = self.session.get(key, payload=payload, timeout=self.timeout_s)
        for reply in replies:
            if reply.ok is not None:
                return unpack(reply.ok.payload.to_bytes())
            err = unpack(reply.err.payload.to_bytes())
            raise RemotePolicyError(f"{key}: {err.get('error', err) if isinstance(err, dict) else err}")
        if time.monotonic() - t0 < 0.5 * self.timeout_s:  # zenoh knew of no queryable: nothing to wait for
            raise RemotePolicyError(f"{key}: no policy server reachable (none declared {key} to this session yet; "
                                    "is it running, and connected?)")  # fmt: skip
        raise RemotePolicyError(f"{key}: no reply within {self.timeout_s:g} s (is the policy server running?)")

    def metadata(self) -> dict[str, Any]:
        return self._get(f"{self.key}/meta")

    def wait_for_server(self, timeout_s: float = 10.0) -> dict[str, Any]:
        """The server's metadata, asked until it answers (a session that has just connected has
        not yet heard of the server's queryables) or ``timeout_s`` passes.

        Raises:
            RemotePolicyError: no answer within ``timeout_s``.
        """
        end = time.monotonic() + timeout_s
        while True:
            try:
                return self.metadata()
            except RemotePolicyError:
                if time.monotonic() >= end:
                    raise
                time.sleep(0.05)

    def __call__(self, inputs: Mapping[str, np.ndarray]) -> np.ndarray:
        t0 = time.perf_counter()
        reply = self._get(f"{self.key}/infer", pack(dict(inputs)))
        self.last_timings = dict(reply["timings"], round_trip_ms=(time.perf_counter() - t0) * 1e3)
        return reply["actions"]
