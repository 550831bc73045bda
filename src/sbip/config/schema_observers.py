"""The tuning of the services that watch a run: the recorder, the Foxglove scene (and
the --render video) and the live Foxglove bridge. Defaults here; any file overrides them."""

from __future__ import annotations

from typing import Annotated

from msgspec import Meta

from sbip.config.schema_types import Fraction, Pos, PosInt, Section, doc


class Recorder(Section, kw_only=True):
    """src/sbip/recording/recorder.py."""

    flush_period: Annotated[
        Pos, doc("[s] a chunk is closed and written this often (a SIGKILL loses at most this)")
    ] = 0.25
    queue_limit: Annotated[
        PosInt,
        doc("messages waiting to be written, at most (~20 MB); beyond: dropped and counted"),
    ] = 20000
    drain_period: Annotated[
        Pos,
        doc(
            "[s] the writer takes the messages waiting every this often, in one batch "
            "(receive times are taken on arrival)"
        ),
    ] = 0.01
    stop_quiet_s: Annotated[
        Pos,
        doc(
            "[s] after a stop the recorder writes on until the final status of every "
            "expected service is in, or nothing arrived for this long (a lagging link's "
            "tail still lands; the launcher kills it 20 s after the stop)"
        ),
    ] = 1.0


class View(Section, kw_only=True):
    """What the Foxglove scene (sbip foxglove, sbip export --foxglove) and the --render video
    draw (docs/foxglove.md)."""

    scene_hz: Annotated[
        Pos,
        doc(
            "[Hz robot time] transforms, contacts and plan drawn at most this often "
            "(every message still goes out as JSON)"
        ),
    ] = 50.0
    force_scale: Annotated[Pos, doc("[m/N] length of a contact-force arrow")] = 0.002
    surface_size: Annotated[
        Pos, doc("[m] side of the undeformed terrain surface drawn (centred on the origin)")
    ] = 30.0
    surface_alpha: Annotated[
        Fraction, doc("opacity of the undeformed surface (feet sinking below it stay visible)")
    ] = 0.45
    estimate_size: Annotated[
        Pos, doc("[m] side of the estimated-plane patch (centred on the filtered contact points)")
    ] = 1.2


class Foxglove(Section, kw_only=True):
    """The live bridge (src/sbip/foxglove/bridge.py, docs/foxglove.md)."""

    port: Annotated[
        Annotated[int, Meta(ge=1, le=65535)],
        doc("--foxglove without a port: Foxglove's default WebSocket port"),
    ] = 8765
    host: Annotated[
        str,
        doc("the WebSocket has no client authentication: loopback unless SBIP_SECURITY=off"),
    ] = "127.0.0.1"
    queue_limit: Annotated[
        PosInt,
        doc(
            "messages waiting in the bridge, at most; beyond: dropped and counted "
            "(a viewer never slows the stack)"
        ),
    ] = 2000
    viewer_settle_s: Annotated[
        Pos,
        doc(
            "[s wall] --wait-viewer: after a viewer's first subscription, for the rest of its "
            "subscriptions to arrive before the robot starts"
        ),
    ] = 0.5
