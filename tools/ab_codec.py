"""The message codec's cost, a commit's code against this tree's, alternately.

Each round times, in a fresh process with REV's ``src`` on ``PYTHONPATH`` and then with this
tree's (order alternating, so both sides see the same load), the validated encode, the
trusted encode and the decode of ``sbip bench bus``'s sample messages (float arrays filled
with random values): the median of 5 batches of N/5 calls each.

Example:
    .venv/bin/python tools/ab_codec.py bda3f46 --rounds 3 --out results/bench/codec_ab.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys

from ab_recorder import ROOT, alternate

FIGURES = """
import json, statistics, time
import numpy as np
from sbip.bench.bus import _sample_messages
from sbip.runtime.messages import decode, encode
n, rng, out = {n}, np.random.default_rng(0), {{}}
for name, msg in _sample_messages().items():
    msg = {{k: rng.standard_normal(v.shape) if isinstance(v, np.ndarray) and v.dtype == float
           else v for k, v in msg.items()}}
    payload = encode(name, msg)
    calls = {{"encode_us": lambda: encode(name, msg),
             "encode_trusted_us": lambda: encode(name, msg, trusted=True),
             "decode_us": lambda: decode(name, payload)}}
    out[name] = {{"bytes": len(payload)}}
    for label, call in calls.items():
        batches = []
        for _ in range(5):
            t0 = time.perf_counter()
            for _ in range(n // 5):
                call()
            batches.append((time.perf_counter() - t0) / (n // 5) * 1e6)
        out[name][label] = statistics.median(batches)
print(json.dumps(out))
"""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("rev", help="the commit whose codec is 'before'")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--n", type=int, default=20000, help="calls per figure")
    parser.add_argument("--out", default=None, help="write the JSON report here")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(ROOT / "src"))
    from sbip.bench.context import BenchContext

    ctx_argv = sys.argv[1:] if argv is None else argv
    ctx = BenchContext("codec_ab", ctx_argv)
    runs = alternate(args.rev, args.rounds, FIGURES.format(n=args.n))
    cases = {}
    for side, rounds in runs.items():
        cases[side] = {}
        for msg_type in rounds[0]:
            figures = {
                k: statistics.median(r[msg_type][k] for r in rounds) for k in rounds[0][msg_type]
            }
            figures["trusted_round_trip_us"] = figures["encode_trusted_us"] + figures["decode_us"]
            cases[side][msg_type] = figures
    figures = {"rev": args.rev, "rounds": args.rounds, "n": args.n, "cases": cases}
    report = ctx.tool_report(figures, "tools/ab_codec.py", ctx_argv, args.out)
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
