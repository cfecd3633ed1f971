"""Watch a coperc run from outside: one line per message on coperc/<run>/**.

Needs only eclipse-zenoh and the standard library: the header is read with plain `struct`
as docs/wire-format.md describes (coperc itself is not imported), to show that a third-party
Zenoh client can read the bus.

    python examples/watch_bus.py --connect tcp/127.0.0.1:7447 --run demo
"""

import argparse
import json
import struct
import time
import zlib

import zenoh

HEADER = struct.Struct("<4sH6B16s3I4d4I2I")  # 96 bytes, docs/wire-format.md
KINDS = {1: "candidates", 2: "confidence", 3: "features"}
CODECS = {1: "float32", 2: "float16", 3: "uint8", 4: "uint8_ch", 5: "uint4", 6: "uint4_ch"}


def describe(data: bytes) -> str:
    """kind, sender, frame, shape of a coperc message, or why it is not one."""
    if len(data) < HEADER.size:
        return "not a coperc message"
    (magic, version, kind, _dtype, codec, flags, ndim, _, run, sender, frame, nbytes,
     t, x, y, yaw, *rest) = HEADER.unpack_from(data)
    if magic != b"CPRC":
        return "not a coperc message"
    if version != 2 or zlib.crc32(data[:92]) != rest[5]:
        return f"coperc message, version {version}, bad or unknown header"
    shape = "x".join(str(d) for d in rest[:ndim])
    codec_name = CODECS.get(codec, f"codec{codec}") + "+sparse" * (flags & 1) + "+zstd" * (flags >> 1 & 1)
    body_ok = len(data) == 96 + nbytes and zlib.crc32(data[96:]) == rest[4]
    return (f"{KINDS.get(kind, f'kind{kind}'):10s} sender {sender:<3d} frame {frame:<5d} shape {shape:12s} "
            f"{codec_name:14s} t={t:.2f}s pose=({x:.1f},{y:.1f},{yaw:.2f})" + ("" if body_ok else " BAD BODY"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", default="tcp/127.0.0.1:7447", help="a Zenoh endpoint of the run (its hub or a router)")
    ap.add_argument("--run", required=True, help="run id")
    ap.add_argument("--mode", default="client", choices=["client", "peer"])
    ap.add_argument("--seconds", type=float, default=0, help="stop after this long (0: until Ctrl-C)")
    args = ap.parse_args()

    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(args.mode))
    config.insert_json5("connect/endpoints", json.dumps([args.connect]))
    config.insert_json5("listen/endpoints", "[]")
    config.insert_json5("scouting/multicast/enabled", "false")

    def on_sample(sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        print(f"{time.strftime('%H:%M:%S')} {str(sample.key_expr):45s} {len(data):>9d} B  {describe(data)}",
              flush=True)

    def on_alive(sample: zenoh.Sample) -> None:
        state = "alive" if sample.kind == zenoh.SampleKind.PUT else "gone"
        print(f"{time.strftime('%H:%M:%S')} {str(sample.key_expr):45s} {state}", flush=True)

    with zenoh.open(config) as session:
        session.declare_subscriber(f"coperc/{args.run}/**", on_sample)
        session.liveliness().declare_subscriber(f"coperc/{args.run}/alive/**", on_alive, history=True)
        print(f"watching coperc/{args.run}/** via {args.connect} (Ctrl-C to stop)", flush=True)
        try:
            if args.seconds:
                time.sleep(args.seconds)
            else:
                while True:
                    time.sleep(1)
        except KeyboardInterrupt:
            pass


if __name__ == "__main__":
    main()
