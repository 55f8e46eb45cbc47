#!/usr/bin/env python3
"""Reads a flatd MCAP recording with the official Python `mcap` package and the standard ROS 2
decoder (`mcap-ros2-support`, no ROS install needed) and checks it against a JSON sidecar
written by the Rust test `python_reads_the_recording_bit_exactly` (crates/acquire/tests/recording.rs).

Usage: read_recording.py RECORDING.mcap SIDECAR.json

Checks: every `/flatd/accel` block (t0_ns, sample rate, n_samples, log/publish time, each channel's
float32 samples bit for bit), the `/flatd/truth` and `/flatd/quality` JSON messages, the `flatd`
metadata record, the `site.toml` / `track.toml` attachments and the summary statistics.
Exit status 0 when everything matches, 1 with a message otherwise.

Install: pip install mcap mcap-ros2-support
"""
import json
import struct
import sys

from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory


class JsonDecoderFactory(McapDecoderFactory):
    """JSON topics (`message_encoding` json): the payload is one UTF-8 JSON document."""

    def decoder_for(self, message_encoding, schema):
        if message_encoding == "json":
            return lambda data: json.loads(data)
        return None


def fail(msg):
    print(f"read_recording: FAIL: {msg}")
    sys.exit(1)


def main():
    if len(sys.argv) != 3:
        print(__doc__)
        sys.exit(2)
    rec, side = sys.argv[1], sys.argv[2]
    with open(side) as f:
        want = json.load(f)
    blocks, truth, quality, other = [], [], [], 0
    with open(rec, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory(), JsonDecoderFactory()])
        summary = reader.get_summary()
        if summary is None:
            fail("no summary section")
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            if channel.topic == "/flatd/accel":
                if schema.name != "flatd_msgs/msg/AccelBlock" or schema.encoding != "ros2msg":
                    fail(f"schema {schema.name} / {schema.encoding}")
                if message.log_time != decoded.t0_ns or message.publish_time != decoded.t0_ns:
                    fail(f"log time {message.log_time} != t0_ns {decoded.t0_ns}")
                chans = []
                for c in range(6):
                    xs = list(getattr(decoded, f"ch{c}"))
                    chans.append(struct.pack(f"<{len(xs)}f", *xs).hex())
                blocks.append((decoded.t0_ns, decoded.sample_rate_hz, decoded.n_samples, chans))
            elif channel.topic == "/flatd/truth":
                truth.append(decoded)
            elif channel.topic == "/flatd/quality":
                quality.append(decoded)
            else:
                other += 1
        md = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        att = {a.name: a.data for a in reader.iter_attachments()}
        stats = summary.statistics

    if len(blocks) != len(want["blocks"]):
        fail(f"{len(blocks)} blocks, sidecar has {len(want['blocks'])}")
    for i, (got, exp) in enumerate(zip(blocks, want["blocks"])):
        t0, fs, n, chans = got
        if t0 != exp["t0_ns"] or fs != exp["fs_hz"] or n != exp["n"]:
            fail(f"block {i}: header ({t0}, {fs}, {n}) != ({exp['t0_ns']}, {exp['fs_hz']}, {exp['n']})")
        for c in range(6):
            if chans[c] != exp["f32_le_hex"][c]:
                fail(f"block {i} channel {c}: samples differ")
    # JSON messages: compare parsed values (key order is not significant).
    truth = [json.loads(json.dumps(t)) for t in truth]
    if truth != want["truth"]:
        fail(f"truth messages differ: {truth!r} vs {want['truth']!r}")
    if len(quality) != want["n_quality"]:
        fail(f"{len(quality)} quality messages, sidecar says {want['n_quality']}")
    for q in quality:
        for k in ("t_ns", "duration_ns", "channel", "kind", "detail"):
            if k not in q:
                fail(f"quality message without `{k}`: {q}")
    if other != want["n_other"]:
        fail(f"{other} messages on other topics, sidecar says {want['n_other']}")
    fmd = md.get("flatd")
    if fmd is None:
        fail("no `flatd` metadata record")
    for k, v in want["metadata"].items():
        if fmd.get(k) != v:
            fail(f"metadata {k} = {fmd.get(k)!r}, expected {v!r}")
    json.loads(fmd["channel_map"])
    if att.get("site.toml", b"").decode() != want["site_text"]:
        fail("site.toml attachment differs from the site text")
    if "track.toml" not in att:
        fail("no track.toml attachment")
    if stats is None or stats.message_count != want["n_messages"]:
        fail(f"statistics message_count {None if stats is None else stats.message_count} != {want['n_messages']}")
    print(f"read_recording: OK: {len(blocks)} blocks bit-exact, {len(truth)} truth, {len(quality)} quality messages")


if __name__ == "__main__":
    main()
