"""Zenoh's shared-memory transport is used exactly when [bus] shared_memory asks for it: two real
processes exchange plan-sized payloads over real sessions, and each reports whether it
mapped a Zenoh segment of /dev/shm (the pool that payloads over 3 kB would go through)."""

import json
import subprocess
import sys

import pytest

from sbip.testing import free_port_block

# One side of the exchange: listens (sub) or connects and publishes (pub) 40 payloads of
# 6 kB, then prints what it received and whether /proc/self/maps holds a Zenoh segment.
SIDE = r"""
import json, sys, time
from sbip.runtime.bus import Bus, BusSettings
role, port, shm = sys.argv[1], int(sys.argv[2]), sys.argv[3] == "on"
mine, other = f"tcp/127.0.0.1:{port + (role == 'pub')}", f"tcp/127.0.0.1:{port}"
connect = (other,) if role == "pub" else ()
bus = Bus(BusSettings(f"shm{port}", (mine,), connect, "peer", shm), role)
got = []
bus.subscribe("test/big", lambda key, payload, t: got.append(len(payload)))
if role == "pub":
    time.sleep(1.0)  # the link is up
    for i in range(40):
        bus.publish("test/big", bytes([i % 256]) * 6000)
        time.sleep(0.005)
else:
    print("ready", flush=True)
    deadline = time.monotonic() + 20
    while len(got) < 40 and time.monotonic() < deadline:
        time.sleep(0.01)
maps = open("/proc/self/maps").read()
bus.close()
print(json.dumps({"got": len(got), "sizes": sorted(set(got)), "mapped": ".zenoh" in maps}))
"""


def exchange(shm: bool) -> tuple[dict, dict]:
    port = free_port_block(2)
    flag = "on" if shm else "off"
    sub = subprocess.Popen(
        [sys.executable, "-c", SIDE, "sub", str(port), flag], stdout=subprocess.PIPE, text=True
    )
    try:
        assert sub.stdout.readline().strip() == "ready"
        pub = subprocess.run(
            [sys.executable, "-c", SIDE, "pub", str(port), flag],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert pub.returncode == 0, pub.stderr[-500:]
        out, _ = sub.communicate(timeout=60)
    finally:
        sub.kill()
    return json.loads(pub.stdout.splitlines()[-1]), json.loads(out.splitlines()[-1])


@pytest.mark.parametrize("shm", [False, True])
def test_plan_sized_payloads_use_shared_memory_only_when_configured(shm):
    pub, sub = exchange(shm)
    assert sub["got"] == 40 and sub["sizes"] == [6000]
    # The publisher maps the pool at its first large put; with the transport off neither
    # side maps anything (the check fails if the config key stops reaching Zenoh).
    assert pub["mapped"] is shm
    if not shm:
        assert sub["mapped"] is False
