"""The first plan-sized put of a process, with Zenoh's shared-memory transport on and off.

Each round starts two fresh processes per side (a subscriber that listens, a publisher that
connects), both through ``sbip.runtime.bus`` with ``[bus] shared_memory`` on or off,
alternately; the publisher sends 100 payloads of 6 kB (a plan's size) 10 ms apart and
reports the slowest put, the minor page faults of its thread during that put, the median
put, and whether it mapped a Zenoh segment of /dev/shm.

Example:
    .venv/bin/python tools/zenoh_first_put.py --rounds 5 --out results/bench/zenoh_first_put.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))

from sbip.bench.context import RunContext  # noqa: E402
from sbip.runtime.processes import free_port_block  # noqa: E402

SIDE = r"""
import json, resource, statistics, sys, time
from sbip.runtime.bus import Bus, BusSettings
role, port, shm = sys.argv[1], int(sys.argv[2]), sys.argv[3] == "on"
mine, other = f"tcp/127.0.0.1:{port + (role == 'pub')}", f"tcp/127.0.0.1:{port}"
bus = Bus(BusSettings(f"put{port}", (mine,), (other,) if role == "pub" else (), "peer", shm), role)
if role == "sub":
    got = []
    bus.subscribe("test/big", lambda key, payload, t: got.append(1))
    print("ready", flush=True)
    deadline = time.monotonic() + 30
    while len(got) < 100 and time.monotonic() < deadline:
        time.sleep(0.01)
    bus.close()
    print(json.dumps({"got": len(got)}))
    sys.exit(0)
time.sleep(1.0)  # the link is up
rows = []
for i in range(100):
    f0 = resource.getrusage(resource.RUSAGE_THREAD).ru_minflt
    t0 = time.perf_counter()
    bus.publish("test/big", bytes([i % 256]) * 6000)
    dt = time.perf_counter() - t0
    rows.append((dt * 1e6, resource.getrusage(resource.RUSAGE_THREAD).ru_minflt - f0))
    time.sleep(0.01)
mapped = ".zenoh" in open("/proc/self/maps").read()
bus.close()
worst = max(rows)
print(json.dumps({"worst_put_us": worst[0], "worst_put_minflt": worst[1],
                  "put_p50_us": statistics.median(r[0] for r in rows), "mapped": mapped}))
"""


def one(shm: bool) -> dict:
    port = free_port_block(2)
    flag = "on" if shm else "off"
    cmd = [sys.executable, "-c", SIDE]
    sub = subprocess.Popen([*cmd, "sub", str(port), flag], stdout=subprocess.PIPE, text=True)
    try:
        if sub.stdout.readline().strip() != "ready":
            raise SystemExit("zenoh_first_put: the subscriber did not start")
        pub = subprocess.run([*cmd, "pub", str(port), flag], capture_output=True, text=True)
        if pub.returncode != 0:
            raise SystemExit(f"zenoh_first_put: the publisher failed: {pub.stderr[-300:]}")
        got = json.loads(sub.communicate(timeout=60)[0].splitlines()[-1])["got"]
    finally:
        sub.kill()
    return {**json.loads(pub.stdout.splitlines()[-1]), "received": got}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    context = RunContext(" ".join([".venv/bin/python tools/zenoh_first_put.py", *sys.argv[1:]]))
    runs: dict[str, list[dict]] = {"on": [], "off": []}
    for r in range(args.rounds):
        for side in ("on", "off"):
            run = one(side == "on")
            runs[side].append(run)
            print(f"round {r + 1} shared memory {side}: {json.dumps(run)}", flush=True)
    summary = {
        side: {
            "worst_put_us_median": statistics.median(x["worst_put_us"] for x in rs),
            "worst_put_minflt_median": statistics.median(x["worst_put_minflt"] for x in rs),
            "put_p50_us_median": statistics.median(x["put_p50_us"] for x in rs),
            "mapped_runs": sum(x["mapped"] for x in rs),
            "received_min": min(x["received"] for x in rs),
        }
        for side, rs in runs.items()
    }
    report = {
        "what": "first plan-sized (6 kB) put of a fresh publisher, Zenoh shared memory on/off",
        "rounds": args.rounds,
        "runs": runs,
        "summary": summary,
        "context": context.context(),
    }
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
