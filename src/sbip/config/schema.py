"""The configuration's types: one msgspec Struct per section, the one home of every default.

A field with a default here is per-service tuning: ``config/stack.toml`` does not repeat it
and a robot file (``config/robots/*.toml``) or the user's file overrides it. A field
without a default is set by a file: the stack's own values (mode, rates, latencies, bus, ...)
in ``config/stack.toml``, the robot-specific ones in every robot file, the terrain's in its
preset. ``docs/configuration.md`` is generated from these classes
(``python -m sbip.docs.configuration``).

This module holds the whole run's :class:`Config`; its sections live by group:
``schema_stack`` (config/stack.toml), ``schema_robot`` (the robot and its terrain),
``schema_services`` (the tuning of sim, planner, wbc, estimator, state) and
``schema_observers`` (recorder, scene, Foxglove bridge), on the types of ``schema_types``.
"""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec

from sbip.config.schema_observers import Foxglove, Recorder, View
from sbip.config.schema_robot import Gait, Robot, Terrain
from sbip.config.schema_services import Estimator, Planner, Sim, State, Wbc
from sbip.config.schema_stack import (
    Backend,
    Bus,
    Command,
    Falls,
    Latency,
    Rates,
    Realtime,
    Security,
    Supervision,
    Timeouts,
)
from sbip.config.schema_types import Pos, Section, doc

__all__ = ["Config", "Section"]


class Config(Section, kw_only=True):
    """One run's configuration (what `sbip.config.layers.resolve` returns, as a dict)."""

    mode: Annotated[Literal["lockstep", "realtime"], doc("time mode (docs/time.md)")]
    duration: Annotated[Pos, doc("[s] sim time (lockstep) or wall time (realtime)")]
    rates: Rates
    latency: Latency
    timeouts: Timeouts
    realtime: Realtime
    supervision: Supervision
    backend: Backend
    bus: Bus
    security: Security
    command: Command
    falls: Falls
    robot: Robot
    gait: Gait
    terrain: Terrain
    recorder: Recorder = msgspec.field(default_factory=Recorder)
    sim: Sim = msgspec.field(default_factory=Sim)
    planner: Planner
    wbc: Wbc
    estimator: Estimator = msgspec.field(default_factory=Estimator)
    state: State = msgspec.field(default_factory=State)
    view: View = msgspec.field(default_factory=View)
    foxglove: Foxglove = msgspec.field(default_factory=Foxglove)
