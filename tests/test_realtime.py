"""Real-time discipline: GC scheduling, --rt fallback, and the realtime tick trigger."""

import gc
import itertools
import json
import subprocess
import sys
import threading
import time

import pytest

from sbip.config.layers import resolve
from sbip.runtime.bus import Bus, BusSettings
from sbip.runtime.manifest import cfg_value, stack_manifests
from sbip.runtime.node import ServiceNode
from sbip.runtime.realtime import GcScheduler
from sbip.testing import free_port_block, standing_state_payload


@pytest.fixture
def restore_gc():
    yield
    gc.unfreeze()
    gc.enable()


def test_gc_is_frozen_disabled_and_collected_only_when_idle(restore_gc):
    sched = GcScheduler(every=3, budget_s=0.001)
    sched.start()
    assert not gc.isenabled() and gc.get_freeze_count() > 0
    for _ in range(9):
        sched.idle(time_left_s=0.0005)  # less idle time than the budget: never collect
    assert sched.collections == 0
    for _ in range(9):
        sched.idle(time_left_s=0.01)
    assert sched.collections == 3
    assert not gc.isenabled()  # collecting by hand never re-enables the collector


def _rt_probe(cfg: dict) -> dict:
    code = (
        "import json, os, sys; from sbip.runtime.realtime import apply_rt; "
        f"note = apply_rt('wbc', json.loads({json.dumps(json.dumps(cfg))})); "
        "print(json.dumps({'note': note, 'cpus': sorted(os.sched_getaffinity(0)), "
        "'fifo': os.sched_getscheduler(0) == os.SCHED_FIFO}))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_rt_applies_what_the_os_allows_and_says_what_it_refused():
    one = sorted(__import__("os").sched_getaffinity(0))[:1]
    got = _rt_probe({"cpus": {"wbc": one}, "priority": {"wbc": 5}})
    assert got["cpus"] == one and f"cpus {one}" in got["note"]
    # Root may get SCHED_FIFO, an unprivileged user is refused: the note says which.
    assert got["fifo"] == ("SCHED_FIFO 5" in got["note"] and "refused" not in got["note"])
    bad = _rt_probe({"cpus": {"wbc": [4095]}, "priority": {}})
    assert "refused" in bad["note"] and bad["cpus"] == sorted(__import__("os").sched_getaffinity(0))


def test_default_priorities_are_rate_monotonic_with_the_command_path_on_top():
    """Every ticking service of the stack has a SCHED_FIFO priority under --rt, a faster one
    is never below a slower one (FIFO does not time-slice: a slow tick at a fast service's
    priority holds it for the whole tick), and sim and wbc, the command path, are above the
    other services of their rate."""
    cfg = resolve("anymal_c", None, None, {"mode": "realtime"})
    priority = cfg["realtime"]["priority"]
    rates = {
        name: float(cfg_value(cfg, m.rate))
        for name, m in stack_manifests().items()
        if m.rate is not None
    }
    assert set(rates) <= set(priority), f"no --rt priority for {set(rates) - set(priority)}"
    for fast, slow in itertools.permutations(rates, 2):
        if rates[fast] > rates[slow]:
            assert priority[fast] > priority[slow], (fast, slow)
    control = [s for s in rates if rates[s] == cfg["rates"]["control_hz"]]
    for path in ("sim", "wbc"):
        others = [s for s in control if s not in ("sim", "wbc")]
        assert all(priority[path] > priority[s] for s in others), (path, others)
    assert priority["sim"] > priority["wbc"]
    assert priority["recorder"] < min(priority[s] for s in rates)


def _run_node(
    tick_sleep: float, stamps: list[int], gap_s: float, garbage: bytes | None = None
) -> tuple[list[int], ServiceNode]:
    """A realtime node at 100 Hz fed states at ``stamps`` over real Zenoh; returns the
    stamps it ticked on and the node (its counters: missed periods, skipped, rejected)."""
    port = free_port_block(2)
    ns = f"rt{port}"
    cfg = resolve("anymal_c", None, None, {"mode": "realtime"})
    node = ServiceNode("estimator", cfg, ns, [f"tcp/127.0.0.1:{port}"], [])
    ticked: list[int] = []

    def tick(t_ns, state, inputs):
        ticked.append(t_ns)
        time.sleep(tick_sleep)
        return {}

    runner = threading.Thread(target=node.run_ticks, args=(0.01, tick), daemon=True)
    runner.start()
    pub = Bus(BusSettings(ns, (), (f"tcp/127.0.0.1:{port}",)), "feeder")
    try:
        assert pub.wait_for_peers(["estimator"], 30.0)
        time.sleep(0.3)
        for stamp in stamps:
            pub.publish("robot/state", standing_state_payload(stamp))
            time.sleep(gap_s)
        if garbage is not None:
            pub.publish("robot/state", garbage)
        time.sleep(0.5)
    finally:
        node.stop_event.set()
        runner.join(10)
        pub.close()
    return ticked, node


def test_realtime_ticks_once_per_period_on_the_state_stream(restore_gc):
    # States every 5 ms of robot time, 30-45 ms never sent: the node ticks on the first
    # state of each 10 ms period and counts the two periods it never saw.
    ms = 1_000_000
    stamps = [k * 5 * ms for k in range(20) if not 30 * ms <= k * 5 * ms < 50 * ms]
    ticked, node = _run_node(0.0, stamps, gap_s=0.005)
    assert ticked == [t for t in stamps if t % (10 * ms) == 0]
    assert node.stats.deadline_misses == 2


def test_a_slow_tick_takes_the_newest_state_and_counts_what_it_skipped(restore_gc):
    ms = 1_000_000
    stamps = [k * 5 * ms for k in range(40)]
    ticked, node = _run_node(0.025, stamps, gap_s=0.005)
    missed = node.stats.deadline_misses
    assert ticked[0] == 0 and len(ticked) < 20
    # Every 10 ms period of the stream was either ticked or counted as missed.
    assert len(ticked) + missed == (ticked[-1] // (10 * ms)) + 1
    assert ticked[-1] // (10 * ms) >= stamps[-1] // (10 * ms) - 1


def test_a_node_is_frozen_out_of_the_collector_before_it_is_seen_alive(restore_gc):
    """The start-up collection (tens of ms in a service process) is over before the
    node's liveliness token is out: the backend starts the robot when it sees every
    service alive, so a collection after the token ran inside the first control periods."""
    port = free_port_block(2)
    ns = f"gc{port}"
    cfg = resolve("anymal_c", None, None, {"mode": "realtime"})
    watcher = Bus(BusSettings(ns, (), (f"tcp/127.0.0.1:{port}",)), "watcher")
    seen: list[tuple[bool, int]] = []
    arrived = threading.Event()

    def _on(sample) -> None:
        seen.append((gc.isenabled(), gc.get_freeze_count()))
        arrived.set()

    token_sub = watcher.session.liveliness().declare_subscriber(watcher.key("alive/wbc"), _on)
    node = ServiceNode("wbc", cfg, ns, [f"tcp/127.0.0.1:{port}"], [])
    try:
        time.sleep(0.5)  # the watcher's session has joined the node's
        gc.unfreeze()
        gc.enable()
        garbage = [[i] for i in range(200_000)]  # a collection with work to do
        node.start()
        assert arrived.wait(10), "the node's liveliness never arrived"
        enabled, frozen = seen[0]
        assert not enabled and frozen > len(garbage)
    finally:
        node.stop_event.set()
        node.close()
        token_sub.undeclare()
        watcher.close()


_THREADS = (
    "import os, time, zenoh\n"
    "s = zenoh.open(zenoh.Config()); time.sleep(0.3)\n"
    "print(' '.join(sorted(open(f'/proc/self/task/{t}/comm').read().strip()"
    " for t in os.listdir('/proc/self/task'))))\n"
)


@pytest.mark.parametrize(("mode", "one"), [("lockstep", True), ("realtime", False)])
def test_zenoh_io_threads_follow_the_run_mode(mode, one):
    """sbip up's environment gives a lockstep process one Zenoh worker thread and leaves a
    realtime one Zenoh's pools (config defaults); Zenoh takes the setting (a spelling it
    did not understand would leave its default threads)."""
    from sbip.runtime.bus import zenoh_io_environment

    cfg = resolve("anymal_c", None, None, {"mode": mode})
    env = zenoh_io_environment(cfg["realtime"], mode, {"PATH": "/usr/bin:/bin"})
    assert ("ZENOH_RUNTIME" in env) is one
    names = subprocess.run(
        [sys.executable, "-c", _THREADS], env=env, capture_output=True, text=True, check=True
    ).stdout.split()
    pools = [n for n in names if n.split("-")[0] in ("net", "acc", "rx", "tx")]
    assert ("app-0" in names) and (not pools if one else len(pools) >= 2), names
    # A ZENOH_RUNTIME of the caller's is kept.
    mine = zenoh_io_environment(cfg["realtime"], mode, {"ZENOH_RUNTIME": "(app: ())"})
    assert mine["ZENOH_RUNTIME"] == "(app: ())"


def test_a_slower_service_skips_the_states_between_its_periods_undecoded(restore_gc):
    """A 100 Hz node on a 200 Hz state stream decodes only the states on its period: the
    others are dropped by their header stamp (counted), before decoding or waking the
    loop; a payload whose header cannot be read is still decoded and rejected."""
    ms = 1_000_000
    stamps = [k * 5 * ms for k in range(20)]
    ticked, node = _run_node(0.0, stamps, gap_s=0.005, garbage=b"\x93\x01\x02\x03")
    assert ticked == [t for t in stamps if t % (10 * ms) == 0]
    assert node.stats.deadline_misses == 0
    assert node.skipped_states == sum(1 for t in stamps if t % (10 * ms))
    assert node.rejected.get("robot/state", 0) == 1


def test_port_blocks_lie_outside_the_ephemeral_range_and_are_free():
    """A stack's listening ports are chosen below the kernel's source-port range: there
    the stack's own outgoing connections (and a neighbour's) can take a port between the
    check and the listen, which failed a CI run ("port ... is already in use")."""
    from sbip.runtime.processes import _ephemeral_range, _port_free

    low, high = _ephemeral_range()
    for _ in range(20):
        base = free_port_block(5)
        block = range(base, base + 5)
        assert all(not low <= p <= high for p in block), (base, low, high)
        assert all(_port_free(p) for p in block)
