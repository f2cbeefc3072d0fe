"""The hierarchy's messages between processes and machines: safetensors bytes over ZeroMQ.

A ``Plan``, a ``Chunk`` or an observation travels as one safetensors buffer: its arrays as
tensors, its scalars in the header's metadata. Nothing is pickled, so a message from another
machine cannot run code. ``RemoteChannel`` is the real-clock counterpart of the virtual clock's
``Channel``: ``submit`` sends a request without waiting, ``newest`` collects whatever replies
have arrived (never blocking) and returns the newest, and ``serve`` answers requests in the
process (or on the machine) that runs a system.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import numpy as np
from safetensors import SafetensorError
from safetensors.numpy import load as load_tensors
from safetensors.numpy import save as save_tensors

from physiflow.errors import UserError
from physiflow.hierarchy.messages import Chunk, Plan


def _metadata(data: bytes) -> dict[str, str]:
    """The ``__metadata__`` of a safetensors buffer (its header is JSON after an 8-byte
    little-endian length)."""
    if len(data) < 8:
        raise UserError(f"a hierarchy message of {len(data)} bytes is not a safetensors buffer")
    n = int.from_bytes(data[:8], "little")
    try:
        header = json.loads(data[8 : 8 + n])
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise UserError("a hierarchy message has no readable safetensors header") from None
    if not isinstance(header, dict):
        raise UserError("a hierarchy message's safetensors header is not a JSON object")
    return header.get("__metadata__") or {}


def _array(value) -> np.ndarray:
    """NumPy arrays as they are; torch tensors (a VLA's cached prefix) moved to NumPy."""
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    return np.ascontiguousarray(value)


def encode(
    message: Plan | Chunk | dict[str, np.ndarray], t: float | None = None, plan: Plan | None = None
) -> bytes:
    """A message as bytes. A dict of arrays is an observation (``t``: its time), optionally
    with the ``plan`` a System 1 request conditions on."""
    if isinstance(message, Chunk):
        tensors = {"targets": _array(message.targets)}
        meta = {
            "kind": "chunk",
            "t_obs": message.t_obs,
            "t_release": message.t_release,
            "dt": message.dt,
        }
    elif isinstance(message, Plan):
        c = message.conditioning
        single = c is not None and not isinstance(c, dict)
        arrays = {"conditioning": c} if single else dict(c or {})
        tensors = {f"conditioning.{k}": _array(v) for k, v in arrays.items()}
        meta = {
            "kind": "plan",
            "t_obs": message.t_obs,
            "t_release": message.t_release,
            "step": message.step,
            "done": message.done,
            "refused": message.refused,
            "conditioning": "array" if single else "dict",
        }
    else:
        tensors = {f"obs.{k}": _array(v) for k, v in message.items()}
        meta = {"kind": "observation", "t": t, "plan": None}
        if plan is not None:
            plan_tensors, plan_meta = _split(encode(plan))
            tensors.update({f"plan.{k}": v for k, v in plan_tensors.items()})
            meta["plan"] = plan_meta
    return save_tensors(tensors, metadata={"physiflow": json.dumps(meta)})


def _split(data: bytes) -> tuple[dict[str, np.ndarray], dict]:
    return load_tensors(data), json.loads(_metadata(data)["physiflow"])


def decode(data: bytes) -> tuple[str, Any]:
    """``(kind, message)`` from ``encode``'s bytes: ``("plan", Plan)``, ``("chunk", Chunk)`` or
    ``("observation", (t, arrays))``; a one-line error for anything else."""
    header = _metadata(data)
    try:
        meta = json.loads(header["physiflow"])
        tensors = load_tensors(data)
    except (KeyError, json.JSONDecodeError, ValueError, SafetensorError) as e:
        raise UserError(f"not a physiflow hierarchy message ({type(e).__name__})") from None
    kind = meta.get("kind")
    if kind == "chunk":
        return kind, Chunk(meta["t_obs"], meta["t_release"], tensors["targets"], meta["dt"])
    if kind == "plan":
        arrays = {k.split(".", 1)[1]: v for k, v in tensors.items()}
        conditioning = arrays.get("conditioning") if meta["conditioning"] == "array" else arrays
        plan = Plan(
            meta["t_obs"],
            meta["t_release"],
            conditioning,
            meta["step"],
            meta["done"],
            meta["refused"],
        )
        return kind, plan
    if kind == "observation":
        obs = {k[4:]: v for k, v in tensors.items() if k.startswith("obs.")}
        plan = None
        if meta.get("plan") is not None:
            own = {k[5:]: v for k, v in tensors.items() if k.startswith("plan.")}
            plan = decode(save_tensors(own, metadata={"physiflow": json.dumps(meta["plan"])}))[1]
        return kind, (meta["t"], obs, plan)
    raise UserError(f"a hierarchy message of unknown kind {kind!r}; expected plan, chunk or obs")


def _now() -> float:
    import time

    return time.perf_counter()


class RemoteChannel:
    """A system served elsewhere (``serve``), seen from the control loop: requests go out
    without waiting, replies are collected when they have arrived."""

    def __init__(self, address: str, timeout_s: float = 2.0):
        """``timeout_s``: a request unanswered this long is given up (its system is gone or
        has dropped it), so that the next one can go out."""
        import zmq

        self.context = zmq.Context.instance()
        self.socket = self.context.socket(zmq.DEALER)
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.connect(address)
        self.released: Plan | Chunk | None = None
        self.in_flight = 0
        self.dropped = 0
        self.lost = 0
        self.timeout_s = timeout_s
        self._sent = 0.0

    def submit(self, obs: dict[str, np.ndarray], t: float, plan: Plan | None = None) -> bool:
        """Send the observation of time ``t`` (and for System 1 the plan to follow) as a
        request; returns at once, False when it could not be sent (the system's process is
        gone or not there yet: ZeroMQ would otherwise block the control loop)."""
        import zmq

        try:
            self.socket.send(encode(obs, t, plan), zmq.NOBLOCK)
        except zmq.Again:
            self.dropped += 1
            return False
        self.in_flight += 1
        self._sent = _now()
        return True

    def newest(self) -> Plan | Chunk | None:
        """The newest reply received so far (None before the first); never blocks."""
        import zmq

        while self.socket.poll(0, zmq.POLLIN):
            _, message = decode(self.socket.recv())
            self.in_flight = max(0, self.in_flight - 1)
            if self.released is None or message.t_obs >= self.released.t_obs:
                self.released = message
        if self.in_flight and _now() - self._sent > self.timeout_s:
            self.in_flight, self.lost = 0, self.lost + 1
        return self.released

    def drain(self, timeout_s: float = 2.0) -> None:
        """Wait (up to ``timeout_s``) for the replies still in flight, then forget every reply:
        the next episode starts with none."""
        import time

        deadline = time.perf_counter() + timeout_s
        while self.in_flight > 0 and time.perf_counter() < deadline:
            self.newest()
            time.sleep(0.001)
        self.released, self.in_flight = None, 0

    def close(self) -> None:
        self.socket.close()


def serve(
    address: str,
    compute: Callable[[float, dict[str, np.ndarray], Plan | None], Plan | Chunk],
    stop: Callable[[], bool] = lambda: False,
    poll_ms: int = 50,
) -> int:
    """Answer requests at ``address`` (e.g. ``tcp://*:5555``) with ``compute(t, obs, plan)`` until
    ``stop()``; returns the number of requests answered. Runs a system in its own process or
    on another machine (a GPU server for System 2)."""
    import zmq

    socket = zmq.Context.instance().socket(zmq.ROUTER)
    socket.setsockopt(zmq.LINGER, 0)
    socket.bind(address)
    answered = 0
    try:
        while not stop():
            if not socket.poll(poll_ms, zmq.POLLIN):
                continue
            client, data = socket.recv_multipart()
            kind, request = decode(data)
            if kind != "observation":
                raise UserError(f"a system's server got a {kind}; expected an observation")
            socket.send_multipart([client, encode(compute(*request))])
            answered += 1
    finally:
        socket.close()
    return answered
