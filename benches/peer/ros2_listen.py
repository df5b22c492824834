#!/usr/bin/env python3
"""Listens to a flight flown with `fly --ros2` as a ROS 2 tool would, without ROS 2.

Usage:
    python3 benches/peer/ros2_listen.py [--listen tcp/127.0.0.1:7447] [--seconds 60]

then, in another shell, `groundstation fly --scene case1 --fast --ros2 tcp/127.0.0.1:7447`
(a build with `--features zenoh`). Needs `pip install eclipse-zenoh rosbags xxhash`.

Decodes with libraries that are not ours: Zenoh's Python API for the session,
liveliness tokens and attachments, rosbags for the CDR payloads. Checks what
rmw_zenoh's subscriber needs (src/bus/ros2.rs cites the sources): every sample has a
33-byte attachment whose sequence numbers rise from 1 per publisher and whose GID is
XXH3-128 of a liveliness token declared for that topic; the payloads decode as the
types their keys name. Prints the graph (nodes and publishers) and each topic's count
and last message, and exits 1 if a check failed.
"""

import argparse
import struct
import sys
import time

import xxhash
import zenoh
from rosbags.typesys import Stores, get_typestore

TYPES = {
    "geometry_msgs::msg::dds_::PoseStamped_": "geometry_msgs/msg/PoseStamped",
    "std_msgs::msg::dds_::String_": "std_msgs/msg/String",
}


def gid_of(token):
    h = xxhash.xxh3_128(token.encode()).intdigest()
    return (h & (2**64 - 1)).to_bytes(8, "little") + (h >> 64).to_bytes(8, "little")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--listen", default="tcp/127.0.0.1:7447")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--domain", type=int, default=0)
    args = ap.parse_args()
    ts = get_typestore(Stores.ROS2_JAZZY)
    conf = zenoh.Config()
    conf.insert_json5("listen/endpoints", f'["{args.listen}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    tokens, gone, samples = {}, set(), {}
    errors = []

    def on_token(sample):
        key = str(sample.key_expr)
        if sample.kind == zenoh.SampleKind.DELETE:
            gone.add(key)
        else:
            tokens[key] = gid_of(key)

    def on_sample(sample):
        key = str(sample.key_expr)
        att = sample.attachment
        if att is None:
            errors.append(f"{key}: no attachment")
            return
        att = att.to_bytes()
        if len(att) != 33 or att[16] != 16:
            errors.append(f"{key}: attachment of {len(att)} bytes")
            return
        seq, _stamp = struct.unpack("<qq", att[:16])
        samples.setdefault(key, []).append((seq, att[17:], sample.payload.to_bytes()))

    with zenoh.open(conf) as session:
        session.liveliness().declare_subscriber(
            f"@ros2_lv/{args.domain}/**", on_token, history=True)
        session.declare_subscriber(f"{args.domain}/**", on_sample)
        print(f"listening on {args.listen} for {args.seconds} s", file=sys.stderr)
        began, quiet_since = time.time(), None
        while time.time() - began < args.seconds:
            time.sleep(0.2)
            if tokens and set(tokens) <= gone:
                break  # every entity seen has gone: the flight is over
    nodes = [k for k in tokens if "/NN/" in k]
    print("nodes:", *nodes, sep="\n  ")
    for key, got in sorted(samples.items()):
        chunks = key.split("/")
        typ = TYPES.get(chunks[-2])
        if typ is None:
            errors.append(f"{key}: unknown type")
            continue
        seqs = [s for s, _, _ in got]
        if seqs != sorted(seqs) or len(set(seqs)) != len(seqs) or seqs[0] < 1:
            errors.append(f"{key}: sequence numbers not rising from 1")
        topic = "%" + "%".join(chunks[1:-2])
        owners = [k for k in tokens if f"/MP/" in k and f"/{topic}/" in k]
        if not owners or any(g != tokens[owners[0]] for _, g, _ in got):
            errors.append(f"{key}: GID is not that of a publisher token of the topic")
        last = ts.deserialize_cdr(got[-1][2], typ)
        if typ.endswith("PoseStamped"):
            p = last.pose.position
            text = f"frame {last.header.frame_id!r}, last ({p.x:.3f}, {p.y:.3f}, {p.z:.3f})"
        else:
            text = repr(last.data)
        print(f"/{'/'.join(chunks[1:-2])} [{typ}]: {len(got)} samples, seq {seqs[0]}..{seqs[-1]}, {text}")
    print(f"{len(tokens)} tokens, {len(gone)} withdrawn at the end")
    for e in errors[:20]:
        print("FAILED:", e)
    sys.exit(1 if errors or not samples else 0)


if __name__ == "__main__":
    main()
