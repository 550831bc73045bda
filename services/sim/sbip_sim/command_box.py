"""The sim's receive side of ``robot/command``: decode, refuse, keep by the stamp answered.

``CommandBox.on_payload`` runs on the bus's thread: it decodes a command, applies the
backend's refusal rules (``command_guard``) and stores it by the stamp of the state it
answers. The node loop takes the command answering a tick (lockstep, ``wait``) or the
newest one (realtime, ``latest``). A payload rejected at decoding that still names the
tick it answers is stored as a rejection, so that tick is answered in safe mode.
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Any

import msgpack

from sbip.runtime.messages import MessageError, decode
from sbip.runtime.node import LockstepTimeoutError, ServiceNode
from sbip_sim.command_check import DRIVE_FIELDS
from sbip_sim.command_guard import CommandLimits, refusal


def _peek_input_stamp(payload: bytes) -> int | None:
    """The header's input_stamp (or stamp) of a payload that failed validation, if any."""
    try:
        raw = msgpack.unpackb(payload, raw=False)
        header = raw["header"]
        stamp = header.get("input_stamp")
        stamp = header.get("stamp") if stamp is None else stamp
    except Exception:  # any malformed payload: no stamp to answer
        return None
    return stamp if isinstance(stamp, int) and not isinstance(stamp, bool) else None


class CommandBox:
    """Received commands, by the stamp of the state they answer, and the latest one.

    Decoding runs on Zenoh's thread; the node loop waits on the condition.
    """

    def __init__(
        self,
        node: ServiceNode | None,
        n_joints: int,
        history: int = 256,
        limits: CommandLimits | None = None,
    ) -> None:
        self.node = node
        self.limits = limits
        self.now_ns: int | None = None  # stamp of the newest state published
        self.dims = {"nj": n_joints}
        self.history = history
        self.cond = threading.Condition()
        self.by_stamp: collections.OrderedDict[int, tuple[dict | None, str | None]] = (
            collections.OrderedDict()
        )
        self.latest: dict | None = None
        self.latest_stamp: int | None = None
        self.latest_recv_ns = 0
        self.received = 0

    def on_payload(self, rel: str, payload: bytes, t_recv: int) -> None:
        """Zenoh callback for ``robot/command``."""
        try:
            msg = decode("robot_command", payload, self.dims)
        except MessageError as exc:
            if self.node is not None:
                self.node.reject(rel, str(exc))
            stamp = _peek_input_stamp(payload)
            if stamp is not None:
                self._store(stamp, None, f"rejected command: {exc}")
            return
        header = msg["header"]
        stamp = header["input_stamp"] if header.get("input_stamp") is not None else header["stamp"]
        if self.limits is not None:
            refused = refusal(msg, stamp, self.now_ns, self.limits)
            if refused is not None:
                reason, detail = refused
                if self.node is not None:
                    self.node.reject(f"{rel}:{reason}", detail)
                if reason != "ahead_of_robot_time":  # a future tick is never answered early
                    self._store(stamp, None, f"refused command: {detail}")
                return
        self._store(stamp, msg, None, t_recv)

    def _store(self, stamp: int, msg: dict | None, reason: str | None, t_recv: int = 0) -> None:
        with self.cond:
            if stamp in self.by_stamp and self.by_stamp[stamp][0] is not None and msg is None:
                return  # a valid answer to this tick already arrived
            self.by_stamp[stamp] = (msg, reason)
            while len(self.by_stamp) > self.history:
                self.by_stamp.popitem(last=False)
            if msg is not None:
                self.received += 1
                if self.latest_stamp is None or stamp >= self.latest_stamp:
                    self.latest, self.latest_stamp = msg, stamp
                    self.latest_recv_ns = t_recv
            self.cond.notify_all()

    def wait(
        self, stamp: int, timeout: float, stop: threading.Event
    ) -> tuple[dict | None, str | None]:
        """The command answering ``stamp`` (lockstep); LockstepTimeoutError after ``timeout``."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while stamp not in self.by_stamp:
                if stop.is_set():
                    return None, "stopping"
                left = deadline - time.monotonic()
                if left <= 0:
                    raise LockstepTimeoutError(
                        f"sim: no robot/command for the state at {stamp} ns within {timeout} s "
                        "(is the wbc running? A wbc that waits for its own inputs says which "
                        "in its log)"
                    )
                self.cond.wait(min(left, 0.1))
            msg, reason = self.by_stamp.pop(stamp)
            for old in [s for s in self.by_stamp if s < stamp]:
                del self.by_stamp[old]
            return msg, reason


def command_fields(msg: dict | None) -> dict[str, Any] | None:
    """The drive fields of a decoded ``robot_command`` (None stays None)."""
    if msg is None:
        return None
    return {key: msg.get(key) for key in DRIVE_FIELDS}
