"""What a pure tick returns to its node shell: outputs, rejections and a status note as data.

The planner's, estimator's and state estimator's ticks hold no node (like the WBC's
``WbcTicker``): they return a :class:`TickResult`, and the service's ``main`` applies it
(:func:`apply_to_node`) while drivers without a node (``sbip regress``, benchmarks, tests)
log it (:func:`log_rejections`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from sbip.runtime.node import ServiceNode

log = logging.getLogger("sbip")


@dataclass(frozen=True, slots=True)
class Rejection:
    """An input or a tick the service could not use, to be counted on the node under
    ``key`` (``ServiceNode.reject``)."""

    key: str
    reason: str


# (Not frozen: a frozen dataclass's __init__ costs about a microsecond more, every tick.)
@dataclass(slots=True)
class TickResult:
    """What one tick (or one asynchronous input, e.g. ``operator/cmd_vel``) asks of the
    node: publish ``outputs``, count ``rejections`` in order, then set the status note to
    ``note`` (None: leave it)."""

    outputs: dict[str, dict]
    rejections: tuple[Rejection, ...] = ()
    note: str | None = None


def apply_to_node(node: ServiceNode, result: TickResult) -> dict[str, dict]:
    """Count ``result``'s rejections on ``node``, set its note; return the outputs."""
    for r in result.rejections:
        node.reject(r.key, r.reason)
    if result.note is not None:
        node.note = result.note
    return result.outputs


def log_rejections(service: str, result: TickResult) -> dict[str, dict]:
    """For a driver without a node: log ``result``'s rejections as ``service``'s; return
    the outputs."""
    for r in result.rejections:
        log.warning("%s: %s: %s", service, r.key, r.reason)
    return result.outputs
