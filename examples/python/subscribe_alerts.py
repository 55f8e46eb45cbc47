#!/usr/bin/env python3
"""Subscribe to a flatd site's alerts over iceoryx2 shared memory and print them as JSON lines.

Needs the PyPI package of the iceoryx2 release flatd is built with:

    pip install 'iceoryx2==0.10.*'

Usage:

    python3 subscribe_alerts.py --site SITE_ID [--prefix flatd] [--count N] [--timeout SECONDS]

Prints one JSON object per alert, with the same fields as `flatd alerts` (and the journal):
id, seq, level, level_name, wheel {train_index, axle_index, side, vehicle_index?, vehicle_id?},
passage_time_ns, speed_mps, peak_force_n, peak_force_std_n, load_ratio, load_ratio_std,
load_ratio_interval_95 and peak_force_interval_95_n (when the estimate had them), decided_on
(estimate, lower_95 or upper_95: what the level was decided on), clipped (true only when
every sensor of the rail clipped, so the figures are from clipped signals and biased low), severity. Repeats of an alert (same id, e.g. after a daemon restart) are printed once.

The ctypes structure below mirrors `flatd_bus::payload::AlertPayload` (`#[repr(C)]`, format
version 3) field for field; the service settings mirror `flatd_bus::BusOptions::default()`.
Both must change together with the Rust side.
"""

import argparse
import ctypes
import json
import math
import sys
import time

import iceoryx2 as iox2

FORMAT_VERSION = 3
ID_BYTES = 128
LEVEL_NAME_BYTES = 32
VEHICLE_ID_BYTES = 64
PRESENT_VEHICLE_INDEX = 1 << 1
PRESENT_VEHICLE_ID = 1 << 2
PRESENT_RATIO_INTERVAL = 1 << 11
PRESENT_FORCE_INTERVAL = 1 << 12
PRESENT_LOWER_BOUND = 1 << 13
DECIDED_ON = ["estimate", "lower_95", "upper_95"]

# flatd_bus::BusOptions::default(), alerts service.
ALERTS_HISTORY = 256
SUBSCRIBER_BUFFER = 1024
MAX_SUBSCRIBERS = 8
MAX_PUBLISHERS = 2
MAX_NODES = 16


class AlertPayload(ctypes.Structure):
    """Mirror of flatd_bus::payload::AlertPayload."""

    _fields_ = [
        ("format_version", ctypes.c_uint32),
        ("present", ctypes.c_uint32),
        ("seq", ctypes.c_uint64),
        ("passage_time_ns", ctypes.c_int64),
        ("train_index", ctypes.c_uint32),
        ("axle_index", ctypes.c_uint32),
        ("vehicle_index", ctypes.c_uint32),
        ("level", ctypes.c_uint8),
        ("side", ctypes.c_uint8),
        ("decided_on", ctypes.c_uint8),
        ("_pad0", ctypes.c_uint8 * 1),
        ("speed_mps", ctypes.c_double),
        ("peak_force_n", ctypes.c_double),
        ("peak_force_std_n", ctypes.c_double),
        ("load_ratio", ctypes.c_double),
        ("load_ratio_std", ctypes.c_double),
        ("severity", ctypes.c_double),
        ("load_ratio_lower_95", ctypes.c_double),
        ("load_ratio_upper_95", ctypes.c_double),
        ("peak_force_lower_95_n", ctypes.c_double),
        ("peak_force_upper_95_n", ctypes.c_double),
        ("id", ctypes.c_uint8 * ID_BYTES),
        ("level_name", ctypes.c_uint8 * LEVEL_NAME_BYTES),
        ("vehicle_id", ctypes.c_uint8 * VEHICLE_ID_BYTES),
    ]

    @staticmethod
    def type_name() -> str:
        """The type name the Rust side registers (`#[type_name(...)]`)."""
        return "flatd_AlertPayload"


assert ctypes.sizeof(AlertPayload) == 344, ctypes.sizeof(AlertPayload)


def _text(arr) -> str:
    raw = bytes(arr)
    return raw.split(b"\0", 1)[0].decode("utf-8")


def _num(x: float):
    # JSON has no NaN; flatd writes null for a missing severity in the same way.
    return None if math.isnan(x) else x


def to_dict(p: AlertPayload) -> dict:
    """The alert as the same JSON object flatd writes."""
    if p.format_version != FORMAT_VERSION:
        raise ValueError(f"alert payload format version {p.format_version}, this script reads {FORMAT_VERSION}")
    wheel = {
        "train_index": p.train_index,
        "axle_index": p.axle_index,
        "side": "left" if p.side == 0 else "right",
    }
    if p.present & PRESENT_VEHICLE_INDEX:
        wheel["vehicle_index"] = p.vehicle_index
    if p.present & PRESENT_VEHICLE_ID:
        wheel["vehicle_id"] = _text(p.vehicle_id)
    if p.decided_on >= len(DECIDED_ON):
        raise ValueError(f"alert payload decided_on {p.decided_on} is not 0, 1 or 2")
    out = {
        "id": _text(p.id),
        "seq": p.seq,
        "level": p.level,
        "level_name": _text(p.level_name),
        "wheel": wheel,
        "passage_time_ns": p.passage_time_ns,
        "speed_mps": p.speed_mps,
        "peak_force_n": p.peak_force_n,
        "peak_force_std_n": p.peak_force_std_n,
        "load_ratio": p.load_ratio,
        "load_ratio_std": p.load_ratio_std,
    }
    # Same key order as flatd's JSON (serde: the struct's field order).
    if p.present & PRESENT_RATIO_INTERVAL:
        out["load_ratio_interval_95"] = [p.load_ratio_lower_95, p.load_ratio_upper_95]
    if p.present & PRESENT_FORCE_INTERVAL:
        out["peak_force_interval_95_n"] = [p.peak_force_lower_95_n, p.peak_force_upper_95_n]
    out["decided_on"] = DECIDED_ON[p.decided_on]
    if p.present & PRESENT_LOWER_BOUND:
        out["clipped"] = True
    out["severity"] = _num(p.severity)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--prefix", default="flatd", help="service prefix ([output] service_prefix)")
    ap.add_argument("--site", required=True, help="site id ([site] id)")
    ap.add_argument("--count", type=int, default=0, help="exit after this many alerts (0: run until Ctrl-C)")
    ap.add_argument("--timeout", type=float, default=0.0, help="exit after this many seconds (0: no limit)")
    args = ap.parse_args()

    iox2.set_log_level_from_env_or(iox2.LogLevel.Warn)
    base = f"{args.prefix.rstrip('/')}/{args.site}"
    node = iox2.NodeBuilder.new().signal_handling_mode(iox2.SignalHandlingMode.HandleTerminationRequests).create(
        iox2.ServiceType.Ipc
    )
    service = (
        node.service_builder(iox2.ServiceName.new(f"{base}/alerts"))
        .publish_subscribe(AlertPayload)
        .enable_safe_overflow(True)
        .history_size(ALERTS_HISTORY)
        .subscriber_max_buffer_size(max(SUBSCRIBER_BUFFER, ALERTS_HISTORY))
        .max_subscribers(MAX_SUBSCRIBERS)
        .max_publishers(MAX_PUBLISHERS)
        .max_nodes(MAX_NODES)
        .open_or_create()
    )
    subscriber = service.subscriber_builder().create()
    events = node.service_builder(iox2.ServiceName.new(f"{base}/events")).event().open_or_create()
    listener = events.listener_builder().create()
    print(json.dumps({"ready": True, "service": f"{base}/alerts"}), file=sys.stderr, flush=True)

    seen = set()
    printed = 0
    t0 = time.monotonic()
    slice_ = iox2.Duration.from_millis(100)
    try:
        while True:
            while True:
                sample = subscriber.receive()
                if sample is None:
                    break
                alert = to_dict(sample.payload().contents)
                sample.delete()
                if alert["id"] in seen:
                    continue
                seen.add(alert["id"])
                print(json.dumps(alert), flush=True)
                printed += 1
                if args.count and printed >= args.count:
                    return 0
            if args.timeout and time.monotonic() - t0 > args.timeout:
                print(f"timeout after {args.timeout} s with {printed} alerts", file=sys.stderr)
                return 1
            # Wakes on the publisher's event, and every 100 ms for history handed over silently.
            listener.timed_wait(slice_)
            node.wait(iox2.Duration.from_secs(0))
    except iox2.NodeWaitFailure:
        return 0  # Ctrl-C / SIGTERM
    except iox2.ListenerWaitError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
