"""Bus latency and throughput: Zenoh (coperc.comm.bus) against a raw loopback TCP socket.

Two processes on this machine. Latency: ping-pong, one-way = round trip / 2 (median and p90).
Throughput: the sender streams n messages, the receiver acknowledges the last one; bytes / time.
Both transports move the same bytes through Python on both ends (the Zenoh side through
Bus.subscribe's queue, as the agents do), so the difference is the transport.

    .venv/bin/python benchmarks/bench_bus.py [--rounds 100] [--stream 40] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import socket
import statistics
import struct
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from coperc.comm import keys  # noqa: E402
from coperc.comm.bus import Bus  # noqa: E402
from coperc.comm.bus_config import BusConfig, free_port  # noqa: E402

RUN = "bench"
SIZES = {  # name: bytes on the wire (96-byte header + body), docs/wire-format.md
    "ping 64 B": 64,
    "confidence 3x128x128 f16": 96 + 3 * 128 * 128 * 2,
    "features 64x32x32 f16": 96 + 64 * 32 * 32 * 2,
    "candidates 30x3x128x128 u8": 96 + 8 + 30 * 3 * 128 * 128,
}
ECHO, SINK, ACK = b"E", b"S", b"A"
LEN = struct.Struct("<I")


def zenoh_peer(cfg_json: str) -> None:
    """Echo E messages, swallow S, answer A with the count of S seen: on coperc/bench/control/pong."""
    with Bus(BusConfig.from_json(cfg_json)) as bus:
        sub = bus.subscribe(keys.control(RUN, "ping"), maxsize=100_000)
        pong = bus.publisher(keys.control(RUN, "pong"))
        pong.wait_for_subscribers(1, timeout=20)
        bus.declare_liveliness("bench", "echo")
        sunk = 0
        while (r := sub.get(timeout=30)) is not None:
            op = r.payload[:1]
            if op == ECHO:
                pong.put(r.payload)
            elif op == SINK:
                sunk += 1
            elif op == ACK:
                pong.put(ACK + struct.pack("<Q", sunk))
                sunk = 0
            else:
                break


def _recv_exact(sock: socket.socket, n: int) -> bytearray:
    buf = bytearray(n)
    view, got = memoryview(buf), 0
    while got < n:
        k = sock.recv_into(view[got:])
        if not k:
            raise EOFError
        got += k
    return buf


def tcp_peer(port: int) -> None:
    with socket.create_connection(("127.0.0.1", port)) as s:
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sunk = 0
        while True:
            try:
                n = LEN.unpack(_recv_exact(s, 4))[0]
            except EOFError:
                return
            data = bytes(_recv_exact(s, n))  # copy, like Received.payload
            op = data[:1]
            if op == ECHO:
                s.sendall(LEN.pack(n) + data)
            elif op == SINK:
                sunk += 1
            elif op == ACK:
                s.sendall(LEN.pack(9) + ACK + struct.pack("<Q", sunk))
                sunk = 0


def _stats(rtts: list[float], size: int, n_stream: int, stream_s: float) -> dict:
    one_way = sorted(t / 2 * 1e3 for t in rtts)
    return dict(bytes=size, one_way_median_ms=statistics.median(one_way),
                one_way_p90_ms=one_way[int(0.9 * (len(one_way) - 1))],
                throughput_MBps=size * n_stream / stream_s / 1e6, msgs_per_s=n_stream / stream_s)


def bench_zenoh(blobs: dict, rounds: int, stream: int, ctx) -> dict:
    hub = BusConfig.hub(RUN)
    proc = ctx.Process(target=zenoh_peer, args=(BusConfig.member(RUN, hub.hub_endpoint).to_json(),))
    out = {}
    with Bus(hub) as bus:
        pong = bus.subscribe(keys.control(RUN, "pong"), maxsize=1000)
        proc.start()
        try:
            ping = bus.publisher(keys.control(RUN, "ping"))
            ping.wait_for_subscribers(1, timeout=20)
            bus.wait_for_agents({("bench", "echo")}, timeout=20)
            for name, (echo, sink, n_rounds, n_stream) in blobs.items():
                for _ in range(3):  # warm up
                    ping.put(echo)
                    pong.get(timeout=10)
                rtts = []
                for _ in range(n_rounds):
                    t0 = time.perf_counter()
                    ping.put(echo)
                    r = pong.get(timeout=10)
                    rtts.append(time.perf_counter() - t0)
                    assert r is not None and len(r.payload) == len(echo)
                t0 = time.perf_counter()
                for _ in range(n_stream):
                    ping.put(sink)
                ping.put(ACK)
                r = pong.get(timeout=60)
                dt = time.perf_counter() - t0
                assert r is not None and struct.unpack("<Q", r.payload[1:])[0] == n_stream, "lost messages"
                out[name] = _stats(rtts, len(echo), n_stream, dt)
            ping.put(b"Q")
        finally:
            proc.join(10)
            if proc.is_alive():
                proc.kill()
    return out


def bench_tcp(blobs: dict, ctx) -> dict:
    port = free_port()
    srv = socket.create_server(("127.0.0.1", port))
    proc = ctx.Process(target=tcp_peer, args=(port,))
    proc.start()
    out = {}
    try:
        s, _ = srv.accept()
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with s:
            for name, (echo, sink, n_rounds, n_stream) in blobs.items():
                def send(data: bytes) -> None:
                    s.sendall(LEN.pack(len(data)))
                    s.sendall(data)

                def recv() -> bytes:
                    return bytes(_recv_exact(s, LEN.unpack(_recv_exact(s, 4))[0]))
                for _ in range(3):
                    send(echo)
                    recv()
                rtts = []
                for _ in range(n_rounds):
                    t0 = time.perf_counter()
                    send(echo)
                    assert len(recv()) == len(echo)
                    rtts.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                for _ in range(n_stream):
                    send(sink)
                send(ACK)
                assert struct.unpack("<Q", recv()[1:])[0] == n_stream
                out[name] = _stats(rtts, len(echo), n_stream, time.perf_counter() - t0)
    finally:
        srv.close()
        proc.join(10)
        if proc.is_alive():
            proc.kill()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=100, help="ping-pongs per size (a third for >1 MB)")
    ap.add_argument("--stream", type=int, default=40, help="messages per throughput run")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args()
    ctx = mp.get_context("spawn")
    blobs = {}
    for name, n in SIZES.items():
        body = os.urandom(n - 1)
        big = n > 1_000_000
        blobs[name] = (ECHO + body, SINK + body, max(5, args.rounds // 3 if big else args.rounds), args.stream)
    results = {"zenoh": bench_zenoh(blobs, args.rounds, args.stream, ctx), "tcp": bench_tcp(blobs, ctx)}
    print(f"{'payload':28s} {'bytes':>9s} | {'zenoh 1-way ms':>15s} {'p90':>6s} {'MB/s':>7s} | "
          f"{'tcp 1-way ms':>13s} {'p90':>6s} {'MB/s':>7s}")
    for name in SIZES:
        z, t = results["zenoh"][name], results["tcp"][name]
        print(f"{name:28s} {z['bytes']:9d} | {z['one_way_median_ms']:15.3f} {z['one_way_p90_ms']:6.3f} "
              f"{z['throughput_MBps']:7.0f} | {t['one_way_median_ms']:13.3f} {t['one_way_p90_ms']:6.3f} "
              f"{t['throughput_MBps']:7.0f}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
