"""The codec and the bus hop before and after the generated codec was replaced, in one locked run.

Before: commit ``BEFORE_ONE_CODEC`` (``bench/history.py``): source generated and compiled per
message class, four encode and three decode paths, a finiteness screen on the arrays' top bytes,
and the bus's hand-written Future-like waiter. After: this tree (one encoder, ``to_wire`` then
msgpack; one decoder, msgpack then ``from_wire`` field by field; asyncio's own futures).

* Codec: encode and decode of the same 1600-point LaserScan (``bench_bus.make_scan``), each
  tree's own ``LaserScan.encode`` / ``LaserScan.decode`` / ``Message.decode`` (what its bus
  calls), warm (best of rounds, us per call) and cold (one encode + decode every 25 ms, median
  us), alternating old and new twice; the wire bytes' hash shows the payloads are the same.
* Bus hop: each tree's own ``bench/bench_bus.py --no-stages`` (one way, a client process to the
  listening peer, 20 Hz, raw zenoh in the same run), its latency table side by side.

Figures only. Run: ``python -m bench codec_history``. Results of one run are quoted in
docs/architecture.md ("Speed code and its figures").
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bench.history import BEFORE_ONE_CODEC, checkout, rev_label, run_tree  # noqa: E402

CODEC = r"""
import hashlib, json, time, timeit
import numpy as np
from bench.bench_bus import make_scan
from amrd.messages import LaserScan, Message
scan = make_scan(1.0)
payload = scan.encode()
assert LaserScan.decode(payload).range.tobytes() == scan.range.tobytes()
cases = {"encode": scan.encode, "decode": lambda: LaserScan.decode(payload), "decode any": lambda: Message.decode(payload)}
best = {k: float("inf") for k in cases}
for _ in range(7):
    for k, fn in cases.items():
        best[k] = min(best[k], timeit.timeit(fn, number=300) / 300 * 1e6)
cold = []
for _ in range(80):
    time.sleep(0.025)
    t0 = time.perf_counter()
    scan.encode()
    LaserScan.decode(payload)
    cold.append((time.perf_counter() - t0) * 1e6)
best["cold encode+decode"] = float(np.median(cold))
print(json.dumps({"us": best, "bytes": len(payload), "sha": hashlib.sha256(payload).hexdigest()[:12]}))
"""

LATENCY_ROWS = ("raw zenoh", "raw + loop", "Bus, bytes", "Bus, LaserScan")


def codec(tree: Path) -> dict:
    return json.loads(run_tree(tree, ["-c", CODEC]).strip().splitlines()[-1])


def latency_table(text: str) -> dict[str, list[float]]:
    """The rows of bench_bus's latency table: name -> [n, median, p90, p99, max]."""
    rows = {}
    for line in text.splitlines():
        for name in LATENCY_ROWS:
            rest = line[len(name):].split() if line.startswith(name + " ") else []
            if len(rest) == 5:
                rows[name] = [float(x) for x in rest]
    return rows


def main() -> int:
    before = rev_label(BEFORE_ONE_CODEC)
    after = rev_label("HEAD")
    with checkout(BEFORE_ONE_CODEC) as old:
        trees = {"before": old, "after": REPO}
        codecs: dict[str, list[dict]] = {"before": [], "after": []}
        for _ in range(2):
            for k, tree in trees.items():
                codecs[k].append(codec(tree))
        hops = {k: latency_table(run_tree(tree, ["bench/bench_bus.py", "--no-stages", "--n", "200"])) for k, tree in trees.items()}
    print(f"before: {before} (generated codec)   after: {after} (one encoder, one decoder)")
    shas = {k: {c["sha"] for c in v} for k, v in codecs.items()}
    same = "the same bytes" if shas["before"] == shas["after"] and len(shas["before"]) == 1 else f"DIFFERENT bytes {shas}"
    print(f"codec, LaserScan of 1600 points ({codecs['after'][0]['bytes']} bytes, {same}), us per call")
    print(f"  {'':<22}{'before':>9}{'after':>9}{'after/before':>14}")
    for key in ("encode", "decode", "decode any", "cold encode+decode"):
        b = min(c["us"][key] for c in codecs["before"])
        a = min(c["us"][key] for c in codecs["after"])
        print(f"  {key:<22}{b:9.1f}{a:9.1f}{a / b:14.2f}")
    print("bus hop, one way at 20 Hz, median / p99 ms (each tree's bench_bus --no-stages)")
    print(f"  {'':<16}{'before':>16}{'after':>16}")
    for name in LATENCY_ROWS:
        cells = []
        for k in ("before", "after"):
            r = hops[k].get(name)
            cells.append(f"{r[1]:.3f} / {r[3]:.3f}" if r else "-")
        print(f"  {name:<16}{cells[0]:>16}{cells[1]:>16}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
