#!/usr/bin/env python3
"""Feed a selfcal daemon from Python: publish a recording (recording-format v1)
over iceoryx2 exactly as `selfcal replay` does, with the message layout of
docs/ipc.md. Needs only `pip install iceoryx2==0.10.0`.

    python3 python/selfcal_publish.py RECORDING [--speed 1.0] [--prefix iox2_] [--root selfcal]
"""

import argparse
import ctypes
import os
import sys
import time
import tomllib

import iceoryx2 as iox2

IPC_VERSION = 1


class Point(ctypes.Structure):
    """selfcal::Point, 24 bytes."""

    _fields_ = [
        ("x", ctypes.c_float),
        ("y", ctypes.c_float),
        ("z", ctypes.c_float),
        ("intensity", ctypes.c_float),
        ("t", ctypes.c_float),
        ("ring", ctypes.c_uint16),
        ("flags", ctypes.c_uint16),
    ]

    @staticmethod
    def type_name() -> str:
        return "selfcal::Point"


class ScanHeader(ctypes.Structure):
    """selfcal::ScanHeader, 56 bytes."""

    _fields_ = [
        ("version", ctypes.c_uint32),
        ("point_count", ctypes.c_uint32),
        ("seq", ctypes.c_uint64),
        ("stamp_ns", ctypes.c_uint64),
        ("sensor", ctypes.c_uint8 * 32),
    ]

    @staticmethod
    def type_name() -> str:
        return "selfcal::ScanHeader"


assert ctypes.sizeof(Point) == 24 and ctypes.sizeof(ScanHeader) == 56

FIELD_BYTES = 4  # every stored field is an f32


def read_scan(path, fields):
    """Decodes one .bin file into a ctypes Point array."""
    raw = open(path, "rb").read()
    stride = FIELD_BYTES * len(fields)
    if len(raw) % stride:
        raise ValueError(f"{path}: {len(raw)} bytes is not a whole number of {stride}-byte points")
    n = len(raw) // stride
    floats = (ctypes.c_float * (n * len(fields))).from_buffer_copy(raw)
    pts = (Point * n)()
    col = {f: i for i, f in enumerate(fields)}
    for k in range(n):
        base = k * len(fields)
        p = pts[k]
        p.x = floats[base + col["x"]]
        p.y = floats[base + col["y"]]
        p.z = floats[base + col["z"]]
        if "intensity" in col:
            p.intensity = floats[base + col["intensity"]]
        if "ring" in col:
            p.ring = int(floats[base + col["ring"]])
        if "t" in col:
            p.t = floats[base + col["t"]]
            p.flags = 1
    return pts


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recording")
    ap.add_argument("--speed", type=float, default=1.0, help="playback speed factor")
    ap.add_argument("--prefix", default="iox2_", help="iceoryx2 global.prefix (the daemon's ipc.iceoryx_prefix)")
    ap.add_argument("--root", default="selfcal", help="service root (the daemon's ipc.service_root)")
    ap.add_argument("--wait", type=float, default=30.0, help="seconds to wait for the daemon's subscribers")
    a = ap.parse_args()

    meta = tomllib.load(open(os.path.join(a.recording, "recording.toml"), "rb"))
    sensors = meta["sensor"]

    cfg = iox2.config.default()
    cfg.global_cfg.prefix = iox2.FileName.new(a.prefix)
    node = iox2.NodeBuilder.new().config(cfg).create(iox2.ServiceType.Ipc)

    ports = []
    scans = []
    for si, s in enumerate(sensors):
        name = f"{a.root}/scan/{s['name']}"
        # The daemon created the services and fixed their QoS: open without asking for any.
        svc = (
            node.service_builder(iox2.ServiceName.new(name))
            .publish_subscribe(iox2.Slice[Point])
            .user_header(ScanHeader)
            .open_or_create()
        )
        ev = node.service_builder(iox2.ServiceName.new(name)).event().open_or_create()
        pub = (
            svc.publisher_builder()
            .initial_max_slice_len(65536)
            .allocation_strategy(iox2.AllocationStrategy.PowerOfTwo)
            .create()
        )
        ports.append((svc, pub, ev, ev.notifier_builder().create(), s["name"].encode()))
        d = os.path.join(a.recording, s["name"])
        for f in os.listdir(d):
            if f.endswith(".bin"):
                scans.append((int(f[:-4]), si, os.path.join(d, f)))
    scans.sort()

    t0 = time.monotonic()
    while any(p[0].dynamic_config.number_of_subscribers == 0 for p in ports):
        if time.monotonic() - t0 > a.wait:
            sys.exit("selfcal_publish: no subscriber on the scan services (is `selfcal run` up?)")
        time.sleep(0.02)

    seq = [0] * len(ports)
    start_ns, wall0 = scans[0][0], time.monotonic()
    for stamp, si, path in scans:
        due = (stamp - start_ns) * 1e-9 / a.speed
        lag = due - (time.monotonic() - wall0)
        if lag > 0:
            time.sleep(lag)
        pts = read_scan(path, sensors[si]["fields"])
        _, pub, _, notifier, name = ports[si]
        sample = pub.loan_slice_uninit(len(pts))
        h = sample.user_header().contents
        h.version = IPC_VERSION
        h.point_count = len(pts)
        h.seq = seq[si]
        h.stamp_ns = stamp
        ctypes.memset(ctypes.addressof(h.sensor), 0, 32)
        ctypes.memmove(ctypes.addressof(h.sensor), name, len(name))
        ctypes.memmove(sample.payload_ptr, ctypes.addressof(pts), ctypes.sizeof(pts))
        sample.assume_init().send()
        notifier.notify()
        seq[si] += 1
    print(f"selfcal_publish: published {sum(seq)} scans", file=sys.stderr)
    # Explicit teardown, or the node may be left dead at exit.
    for svc, pub, ev, notifier, _ in ports:
        del notifier, pub, ev, svc
    del ports
    del node


if __name__ == "__main__":
    main()
