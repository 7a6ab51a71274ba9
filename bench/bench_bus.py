"""Bus benchmark: a 1600-point LaserScan (21 KB on the wire) between two processes, through
amrd's ``Bus`` and through raw zenoh in the same run, on the same sessions.

* Latency, one way, at 20 Hz (faster than the A3's 15 Hz scans): the publisher (a child process, zenoh client)
  stamps each message with CLOCK_MONOTONIC, which is shared by all processes on Linux; the
  receiver (this process, the peer that listens, like the daemon) subtracts on arrival.
  - raw:  ``publisher.put(8-byte time + 21 KB)``  ->  zenoh callback reads the 8 bytes.
  - raw + loop: raw bytes handed to the asyncio loop with ``call_soon_threadsafe``, the
          minimal bridge any asyncio program needs (the layer's own cost is bus vs this).
  - bytes: ``bus.publish_bytes`` -> ``bus.subscribe(topic, None)``: the layer's plumbing alone.
  - bus:  ``bus.publish("bench/bus", LaserScan)`` (msgpack encode)  ->  decode on the zenoh
          thread, bounded drop-oldest queue, ``async for msg in sub`` on the asyncio loop: the
          time is taken when the consumer holds the decoded message.
  The blocks alternate, so a burst of load from the other engineers on this shared machine
  hits every path alike. Reported: median, p90, p99, max (ms) and the ratios, against raw
  zenoh and against raw + loop (the floor of any asyncio delivery).
* Stages: separate instrumented blocks of the raw + loop, bare msgpack + loop and typed Bus
  paths stamp each message at the publisher (stamp, after encode, after put) and the receiver
  (zenoh callback entry, after decode, loop / task resumed, consumer); medians and p99 of each
  stamp since the publisher's, so one sees where the layer's time goes.
* Throughput: the publisher sends as fast as it can for a few seconds; messages and MB received
  per second, raw callback vs asyncio consumer (the bus subscription has a 1000-deep queue;
  its drops are reported).
* Codec, in this process, warm: encode and decode of the same LaserScan by amrd's codec (what
  the bus uses), by bare msgpack on the wire map (the floor: no validation, no arrays built)
  and by msgspec (typed msgpack structs in C; the bench extra), the evaluated alternative.
  Best of several rounds, so other engineers' load mostly cancels.
  Cold: one encode + decode every 25 ms, as a 20 Hz topic sees it; on this VM every Python and
  numpy operation then costs about ten times its warm time (caches refilled after each idle
  period), which is what the latency figures pay for, not the bytes.

Figures only, never pass/fail: what matters to the robot is the time from a scan to the wheel
command, of which the bus hop is a part.
Run: ``python -m bench bus`` or ``python bench/bench_bus.py [--n 200] [--rate 20] [--no-stages]``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import struct
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from amrd.bus import Bus, Subscription, free_tcp_port  # noqa: E402
from amrd.config import AmrdConfig, BusConfig  # noqa: E402
from amrd.messages import LaserScan, Message  # noqa: E402

N_POINTS = 1600
RAW_LAT, HOP_LAT, BYTES_LAT, BUS_LAT = "bench/raw", "bench/hop", "bench/bytes", "bench/bus"
RAW_TPUT, BUS_TPUT = "bench/raw_tput", "bench/bus_tput"
# Stage-instrumented twins of the raw, bare-msgpack and typed paths (separate topics and blocks,
# so the instrumentation's own few microseconds never reach the headline figures).
STG_RAW, STG_MSGPACK, STG_BUS = "bench/stg_raw", "bench/stg_msgpack", "bench/stg_bus"
STAGED = ("stg_raw", "stg_msgpack", "stg_bus")


def make_scan(stamp: float) -> LaserScan:
    rng = np.random.default_rng(1)
    a = np.linspace(-np.pi, np.pi, N_POINTS, endpoint=False, dtype=np.float32)
    return LaserScan(stamp=stamp, angle=a, range=rng.uniform(0.2, 25, N_POINTS).astype(np.float32),
                     quality=rng.integers(0, 64, N_POINTS, dtype=np.uint8),
                     time_offset=np.linspace(0, 1 / 15, N_POINTS, dtype=np.float32), scan_time=1 / 15)


# --- publisher (child process) ------------------------------------------------------------

def publisher(endpoint: str, plan: list[tuple[str, float]], rate: float) -> None:
    bus = Bus.client(endpoint)
    try:
        raw_pub = bus._session.declare_publisher(RAW_LAT)
        hop_pub = bus._session.declare_publisher(HOP_LAT)
        raw_tput = bus._session.declare_publisher(RAW_TPUT)
        stg_raw_pub = bus._session.declare_publisher(STG_RAW)
        stg_msgpack_pub = bus._session.declare_publisher(STG_MSGPACK)
        template = make_scan(0.0)
        pad = template.encode()
        wire = template.to_wire()
        pub_stages: dict[str, list[tuple[float, float, float]]] = {k: [] for k in STAGED}
        time.sleep(0.5)  # let the receiver's subscriptions reach this session
        period = 1.0 / rate
        for kind, amount in plan:
            if kind in STAGED:  # stamp -> after encode -> after put, reported on stdout at the end
                out = pub_stages[kind]
                t_next = time.monotonic()
                for _ in range(int(amount)):
                    t_next += period
                    time.sleep(max(0.0, t_next - time.monotonic()))
                    now = time.monotonic()
                    if kind == "stg_raw":
                        data = struct.pack("<d", now) + pad
                        t_enc = time.monotonic()
                        stg_raw_pub.put(data)
                    elif kind == "stg_msgpack":
                        wire["stamp"] = now
                        data = msgpack.packb(wire, use_bin_type=True)
                        t_enc = time.monotonic()
                        stg_msgpack_pub.put(data)
                    else:  # what bus.publish does, with a stamp between its encode and its put
                        template.stamp = now
                        data = template.encode()
                        t_enc = time.monotonic()
                        bus.publish_bytes(STG_BUS, data)
                    out.append((now, t_enc, time.monotonic()))
            elif kind in ("raw", "hop", "bytes", "bus"):
                t_next = time.monotonic()
                for _ in range(int(amount)):
                    t_next += period
                    time.sleep(max(0.0, t_next - time.monotonic()))
                    now = time.monotonic()
                    if kind == "raw":
                        raw_pub.put(struct.pack("<d", now) + pad)
                    elif kind == "hop":
                        hop_pub.put(struct.pack("<d", now) + pad)
                    elif kind == "bytes":
                        bus.publish_bytes(BYTES_LAT, struct.pack("<d", now) + pad)
                    else:
                        template.stamp = now
                        bus.publish(BUS_LAT, template)
            else:  # throughput for `amount` seconds
                t_end = time.monotonic() + amount
                while time.monotonic() < t_end:
                    if kind == "raw_tput":
                        raw_tput.put(struct.pack("<d", time.monotonic()) + pad)
                    else:
                        template.stamp = time.monotonic()
                        bus.publish(BUS_TPUT, template)
            time.sleep(0.3)  # drain between phases
        print(json.dumps(pub_stages), flush=True)
    finally:
        bus.close()


# --- codec (this process) ----------------------------------------------------------------

def _msgspec_cases(scan: LaserScan, payload: bytes) -> dict[str, object]:
    """msgspec (typed msgpack structs in C) on the same wire map, as the evaluated alternative:
    the scan as Structs (the arrays' bytes still turned into numpy arrays and checked here, as
    the bus must), and the bare untyped msgpack decode. Empty when msgspec is not installed."""
    try:
        import msgspec
    except ImportError:
        return {}

    # defstruct, not class statements: this module's annotations are strings (``from __future__
    # import annotations``), which msgspec cannot resolve for classes local to a function
    wire_array = msgspec.defstruct("WireArray", [("dt", str), ("sh", list[int]), ("b", bytes)])
    wire_scan = msgspec.defstruct("WireScan", [("s", str), ("v", int), ("stamp", float), ("frame_id", str),
                                               ("angle", wire_array), ("range", wire_array), ("quality", wire_array),
                                               ("time_offset", wire_array), ("range_min", float), ("range_max", float),
                                               ("scan_time", float)], rename={"s": "_s", "v": "_v"})
    typed = msgspec.msgpack.Decoder(wire_scan)
    encoder = msgspec.msgpack.Encoder()
    wire = scan.to_wire()

    def typed_decode() -> object:
        w = typed.decode(payload)
        arrays = []
        for a, dt in ((w.angle, "<f4"), (w.range, "<f4"), (w.quality, "|u1"), (w.time_offset, "<f4")):
            if a.dt != dt:
                raise ValueError("dtype")
            x = np.frombuffer(a.b, dtype=dt)
            if x.dtype.kind == "f" and not np.isfinite(x).all():
                raise ValueError("finite")
            arrays.append(x)
        return w, arrays

    return {
        "encode msgspec": lambda: encoder.encode(wire),
        "decode msgspec": typed_decode,
        "decode msgspec untyped": lambda: msgspec.msgpack.decode(payload),
    }


def codec_figures(rounds: int = 7, number: int = 300) -> dict[str, float]:
    """Warm per-call times (us) of encode and decode: amrd's codec (the one the bus uses), bare
    msgpack on the wire map (the floor: no validation, no arrays built) and msgspec."""
    import timeit

    import msgpack

    scan = make_scan(1.0)
    payload = scan.encode()
    wire = msgpack.unpackb(payload, raw=False)

    def unpack() -> object:
        return msgpack.unpackb(payload, raw=False, strict_map_key=False)

    cases = {
        "encode amrd": scan.encode,
        "encode msgpack": lambda: msgpack.packb(wire, use_bin_type=True),
        "decode amrd": lambda: LaserScan.decode(payload),
        "decode any amrd": lambda: Message.decode(payload),
        "decode msgpack": unpack,
        **_msgspec_cases(scan, payload),
    }
    best = {name: float("inf") for name in cases}
    for _ in range(rounds):  # interleaved, so a burst of load hits every case alike
        for name, fn in cases.items():
            best[name] = min(best[name], timeit.timeit(fn, number=number) / number * 1e6)
    # Cold: one encode + decode every 25 ms, as the bus sees a 15-20 Hz topic; between calls the
    # other processes on the machine evict this one's caches, which is most of what the latency
    # block above pays for typed messages.
    names = ["amrd"] + (["msgspec"] if "encode msgspec" in cases else [])
    cold: dict[str, list[float]] = {n: [] for n in names}
    for i in range(len(names) * 40):
        time.sleep(0.025)
        name = names[i % len(names)]
        t0 = time.perf_counter()
        cases[f"encode {name}"]()
        cases[f"decode {name}"]()
        cold[name].append((time.perf_counter() - t0) * 1e6)
    for name, v in cold.items():
        best[f"cold {name}"] = float(np.median(v))
    return best


def print_codec(c: dict[str, float]) -> None:
    print(f"codec, warm, best of rounds (us)   {'encode':>8} {'decode':>8} {'sum':>8}")
    for name in ("amrd", "msgpack", "msgspec"):
        if f"encode {name}" in c:
            e, d = c[f"encode {name}"], c[f"decode {name}"]
            print(f"  {name:<33}{e:8.2f} {d:8.2f} {e + d:8.2f}")
    ours = c["encode amrd"] + c["decode amrd"]
    print(f"  decode of any schema (Message.decode, the bus default): {c['decode any amrd']:.2f} us")
    print(f"amrd is {ours / (c['encode msgpack'] + c['decode msgpack']):.2f}x bare msgpack")
    if "encode msgspec" in c:
        print(f"  msgspec untyped decode (the floor of a C decoder): {c['decode msgspec untyped']:.2f} us; "
              f"amrd / msgspec encode+decode {ours / (c['encode msgspec'] + c['decode msgspec']):.2f}")
    print("cold, one encode+decode per 25 ms (median us): " +
          "   ".join(f"{n} {c[f'cold {n}']:.1f}" for n in ("amrd", "msgspec") if f"cold {n}" in c))


# --- receiver (this process) --------------------------------------------------------------

# Stage stamps (CLOCK_MONOTONIC, shared by the two processes) of one staged message, in path order.
STAGES = ("stamp", "encoded", "put", "callback", "decoded", "loop", "consumer")


class _StagedDecode:
    """Stands in for the decoder of a staged subscription: decodes as ``LaserScan`` does and
    stamps the end of the decode."""

    def __init__(self, records: dict[float, list[float]]) -> None:
        self.records = records
        self.entry = float("nan")

    def decode(self, payload: bytes) -> LaserScan:
        msg = LaserScan.decode(payload)
        self.records[msg.stamp] = [msg.stamp, np.nan, np.nan, self.entry, time.monotonic(), np.nan, np.nan]
        return msg


class _StagedSubscription(Subscription):
    """A Bus subscription that stamps zenoh-callback entry, decode end and the moment the loop
    runs the callback that completes the waiting reader's future (bench only)."""

    def __init__(self, bus: Bus, topic: str, maxsize: int) -> None:
        self.records: dict[float, list[float]] = {}
        self.wakes: list[float] = []
        self.staged_decode = _StagedDecode(self.records)

        super().__init__(bus, topic, LaserScan, maxsize, "bench")
        self._decode = self.staged_decode.decode  # the subscription decodes through this

    def _on_sample(self, sample) -> None:
        self.staged_decode.entry = time.monotonic()
        super()._on_sample(sample)

    def _release(self, waiter) -> None:
        self.wakes.append(time.monotonic())
        super()._release(waiter)


def stage_table(records: list[list[float]]) -> dict[str, dict[str, float]]:
    """Per stage: median and p99 of (stage - stamp) in ms over the messages that reached the consumer."""
    a = np.asarray([r for r in records if np.isfinite(r[-1])], dtype=float)
    if not len(a):
        return {}
    rel = (a - a[:, :1]) * 1e3
    return {name: {"median": float(np.nanmedian(rel[:, i])), "p99": float(np.nanpercentile(rel[:, i], 99))}
            for i, name in enumerate(STAGES) if i and np.isfinite(rel[:, i]).any()}

def percentiles(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms)
    return {"n": len(a), "median": float(np.median(a)), "p90": float(np.percentile(a, 90)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max())}


async def receive(n: int, rate: float, blocks: int, tput_s: float, staged: bool) -> dict:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    bus = Bus(AmrdConfig(services=[], bus=BusConfig(listen=[endpoint])))
    raw_lat: list[float] = []
    raw_tput: list[tuple[float, int]] = []
    lock = threading.Lock()
    try:
        def on_raw(sample):  # zenoh thread: no layer at all
            now = time.monotonic()
            b = sample.payload.to_bytes()
            with lock:
                raw_lat.append((now - struct.unpack_from("<d", b)[0]) * 1e3)

        def on_raw_tput(sample):
            b = sample.payload.to_bytes()
            with lock:
                raw_tput.append((time.monotonic(), len(b)))

        loop = asyncio.get_running_loop()
        hop_lat: list[float] = []

        def on_hop_loop(b: bytes) -> None:
            hop_lat.append((time.monotonic() - struct.unpack_from("<d", b)[0]) * 1e3)

        def on_hop(sample):  # the minimal asyncio bridge: raw bytes handed to the loop, nothing else
            loop.call_soon_threadsafe(on_hop_loop, sample.payload.to_bytes())

        subs = [bus._session.declare_subscriber(RAW_LAT, on_raw), bus._session.declare_subscriber(RAW_TPUT, on_raw_tput),
                bus._session.declare_subscriber(HOP_LAT, on_hop)]
        lat_sub = bus.subscribe(BUS_LAT, LaserScan, maxsize=8)
        bytes_sub = bus.subscribe(BYTES_LAT, None, maxsize=8)
        bytes_lat: list[float] = []

        async def consume_bytes():
            async for b in bytes_sub:
                bytes_lat.append((time.monotonic() - struct.unpack_from("<d", b)[0]) * 1e3)

        tput_sub = bus.subscribe(BUS_TPUT, LaserScan, maxsize=1000)
        bus_lat: list[float] = []
        bus_tput: list[float] = []

        async def consume_lat():
            async for msg in lat_sub:
                bus_lat.append((time.monotonic() - msg.stamp) * 1e3)

        async def consume_tput():
            async for _msg in tput_sub:
                bus_tput.append(time.monotonic())

        # Staged paths: raw (bytes handed to the loop), bare msgpack (unpackb, handed to the loop),
        # Bus typed (the real Subscription, stamped at callback entry, decode end, loop wake-up).
        stg_raw_rec: dict[float, list[float]] = {}
        stg_mp_rec: dict[float, list[float]] = {}

        def on_stg_loop(rec: list[float]) -> None:  # the consumer of the raw and msgpack paths
            rec[5] = rec[6] = time.monotonic()

        def on_stg_raw(sample):
            t_entry = time.monotonic()
            b = sample.payload.to_bytes()
            stamp = struct.unpack_from("<d", b)[0]
            rec = stg_raw_rec[stamp] = [stamp, np.nan, np.nan, t_entry, time.monotonic(), np.nan, np.nan]
            loop.call_soon_threadsafe(on_stg_loop, rec)

        def on_stg_msgpack(sample):
            t_entry = time.monotonic()
            obj = msgpack.unpackb(sample.payload.to_bytes(), raw=False, strict_map_key=False)
            rec = stg_mp_rec[obj["stamp"]] = [obj["stamp"], np.nan, np.nan, t_entry, time.monotonic(), np.nan, np.nan]
            loop.call_soon_threadsafe(on_stg_loop, rec)

        subs += [bus._session.declare_subscriber(STG_RAW, on_stg_raw), bus._session.declare_subscriber(STG_MSGPACK, on_stg_msgpack)]
        stg_sub = _StagedSubscription(bus, STG_BUS, maxsize=8)
        bus._subscriptions.append(stg_sub)

        async def consume_staged():
            async for msg in stg_sub:
                now = time.monotonic()
                rec = stg_sub.records.get(msg.stamp)
                if rec is not None:
                    rec[6] = now

        tasks = [asyncio.create_task(consume_lat()), asyncio.create_task(consume_tput()), asyncio.create_task(consume_bytes()),
                 asyncio.create_task(consume_staged())]
        per = max(1, n // blocks)
        plan = []
        for _ in range(blocks):
            plan += [("raw", per), ("hop", per), ("bytes", per), ("bus", per)]
            if staged:
                plan += [(k, max(1, per // 2)) for k in STAGED]
        plan += [("raw_tput", tput_s), ("bus_tput", tput_s)]
        spec = ",".join(f"{k}:{v}" for k, v in plan)
        child = await asyncio.create_subprocess_exec(sys.executable, str(Path(__file__).resolve()), "--role", "publisher",
                                                     "--endpoint", endpoint, "--plan", spec, "--rate", str(rate), cwd=REPO,
                                                     stdout=asyncio.subprocess.PIPE)
        out, _ = await child.communicate()
        rc = child.returncode
        await asyncio.sleep(0.3)
        for t in tasks:
            t.cancel()
        for s in subs:
            s.undeclare()
        if rc != 0:
            raise RuntimeError(f"publisher process failed with exit code {rc}")

        def rate_of(times: list[float]) -> float:
            return (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 and times[-1] > times[0] else 0.0

        stages: dict[str, dict[str, dict[str, float]]] = {}
        if staged:
            pub_stages = json.loads(out.decode().strip().splitlines()[-1])
            wakes = np.asarray(stg_sub.wakes)
            for rec in stg_sub.records.values():  # the first loop wake-up after the callback began
                i = np.searchsorted(wakes, rec[3])
                rec[5] = wakes[i] if i < len(wakes) else np.nan
            for kind, recs in (("stg_raw", stg_raw_rec), ("stg_msgpack", stg_mp_rec), ("stg_bus", stg_sub.records)):
                for t0, t_enc, t_put in pub_stages[kind]:
                    rec = recs.get(t0)
                    if rec is not None:
                        rec[1], rec[2] = t_enc, t_put
                stages[kind] = stage_table(list(recs.values()))
        size = len(make_scan(0.0).encode())
        return {"raw": percentiles(raw_lat), "hop": percentiles(hop_lat), "bytes": percentiles(bytes_lat), "bus": percentiles(bus_lat), "size": size,
                "raw_tput": rate_of([t for t, _ in raw_tput]), "bus_tput": rate_of(bus_tput),
                "bus_tput_drops": tput_sub.drops, "bus_lat_drops": lat_sub.drops,
                "sent_per_kind": per * blocks, "stages": stages}
    finally:
        bus.close()


def print_stages(stages: dict[str, dict[str, dict[str, float]]]) -> None:
    print("stages, ms since the publisher's stamp, median / p99 (separate instrumented blocks):")
    cols = STAGES[1:]
    print(f"  {'path':<13}" + "".join(f"{c:>14}" for c in cols))
    labels = {"stg_raw": "raw + loop", "stg_msgpack": "msgpack+loop", "stg_bus": "Bus LaserScan"}
    for kind, table in stages.items():
        cells = [f"{table[c]['median']:6.3f}/{table[c]['p99']:<6.2f}" if c in table else "-" for c in cols]
        print(f"  {labels[kind]:<13}" + "".join(f"{c:>14}" for c in cells))
    print("  encoded/put: publisher (encode = struct stamp, msgpack.packb of the wire map, LaserScan.encode);\n"
          "  callback: entry of zenoh's callback; decoded: after payload.to_bytes() (+ unpackb, + LaserScan.decode);\n"
          "  loop: the callback handed over by call_soon_threadsafe runs on the loop (Bus: it completes the reader's future;\n"
          "  the task resumes in the next loop iteration);\n"
          "  consumer: the message in user code")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="amrd Bus vs raw zenoh: 1600-point scan, two processes")
    ap.add_argument("--role", choices=["receiver", "publisher"], default="receiver")
    ap.add_argument("--endpoint", default="")
    ap.add_argument("--plan", default="")
    ap.add_argument("--n", type=int, default=200, help="latency samples per path")
    ap.add_argument("--rate", type=float, default=20.0, help="publication rate for latency (Hz)")
    ap.add_argument("--blocks", type=int, default=4, help="alternating raw/bus blocks")
    ap.add_argument("--tput-s", type=float, default=2.0, help="seconds of throughput per path")
    ap.add_argument("--no-stages", action="store_true", help="skip the stage-instrumented blocks")
    args = ap.parse_args(argv)
    if args.role == "publisher":
        plan = [(k, float(v)) for k, v in (item.split(":") for item in args.plan.split(","))]
        publisher(args.endpoint, plan, args.rate)
        return 0
    r = asyncio.run(receive(args.n, args.rate, args.blocks, args.tput_s, not args.no_stages))
    raw, hop, byt, bus = r["raw"], r["hop"], r["bytes"], r["bus"]
    print(f"LaserScan of {N_POINTS} points = {r['size']} bytes, {r['sent_per_kind']} messages per path at {args.rate:g} Hz, "
          f"{args.blocks} alternating blocks; one way, client process -> listening peer")
    print(f"{'latency (ms)':<15} {'n':>5} {'median':>8} {'p90':>8} {'p99':>8} {'max':>8}")
    for name, s in (("raw zenoh", raw), ("raw + loop", hop), ("Bus, bytes", byt), ("Bus, LaserScan", bus)):
        print(f"{name:<15} {s['n']:>5} {s['median']:>8.3f} {s['p90']:>8.3f} {s['p99']:>8.3f} {s['max']:>8.3f}")
    print("  raw zenoh: arrival in zenoh's callback thread; raw + loop: the same bytes handed to the asyncio\n"
          "  loop with call_soon_threadsafe (the least any asyncio program must do); Bus, bytes: the layer's\n"
          "  plumbing only (bounded drop-oldest queue, await sub.get(), msg_type=None); Bus, LaserScan: typed\n"
          "  messages, msgpack encode + decode + validation (dtype, shape, finiteness) on top")
    def ratio(path: dict, base: dict) -> str:
        return f"{path['median'] / base['median']:5.2f} / {path['p99'] / base['p99']:<5.2f}"

    print("ratios, median / p99:")
    print(f"  LaserScan  / raw zenoh  {ratio(bus, raw)}  "
          f"(added {bus['median'] - raw['median']:+.3f} / {bus['p99'] - raw['p99']:+.3f} ms)")
    print(f"  raw + loop / raw zenoh  {ratio(hop, raw)}  the floor: handing a sample to asyncio, before any layer")
    print(f"  LaserScan  / raw + loop {ratio(bus, hop)}  the layer's own cost, typed messages "
          f"(added {bus['median'] - hop['median']:+.3f} / {bus['p99'] - hop['p99']:+.3f} ms)")
    print(f"  bytes      / raw + loop {ratio(byt, hop)}  the layer's plumbing alone")
    if r["stages"]:
        print_stages(r["stages"])
    print(f"throughput     raw zenoh {r['raw_tput']:8.0f} msg/s ({r['raw_tput'] * r['size'] / 1e6:6.1f} MB/s)   "
          f"amrd Bus {r['bus_tput']:8.0f} msg/s ({r['bus_tput'] * r['size'] / 1e6:6.1f} MB/s, {r['bus_tput_drops']} dropped by the bounded queue)"
          f"   ratio {r['bus_tput'] / r['raw_tput'] if r['raw_tput'] else float('nan'):.2f}")
    if r["bus_lat_drops"]:
        print(f"note: {r['bus_lat_drops']} latency samples were dropped by the bus queue (the loop fell behind)")
    print_codec(codec_figures())
    return 0


if __name__ == "__main__":
    sys.exit(main())
