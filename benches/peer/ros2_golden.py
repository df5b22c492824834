#!/usr/bin/env python3
"""The golden values of src/bus/ros2.rs's tests, from an implementation that is not ours.

Usage:
    python3 benches/peer/ros2_golden.py

Prints, from `rosbags` (pure-Python ROS 2 message definitions, CDR serialiser and
REP-2011 type hashes; `pip install rosbags==0.11.9 xxhash`):
- the RIHS01 type hashes of geometry_msgs/msg/PoseStamped and std_msgs/msg/String in
  the Jazzy, Kilted and Lyrical type stores (the constants POSE_STAMPED and STRING);
- the CDR bytes of the PoseStamped and the String the tests write;
- the GID rmw_zenoh gives the talker of its design document (stock XXH3-128 of the
  liveliness token, low 64 bits first), the golden of src/bus/ros2_mirror.rs's test.
"""

import xxhash
from rosbags.typesys import Stores, get_typestore

TALKER_TOKEN = (
    "@ros2_lv/0/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
    "std_msgs::msg::dds_::String_/"
    "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,"
)


def main():
    for store in (Stores.ROS2_JAZZY, Stores.ROS2_KILTED, Stores.ROS2_LYRICAL):
        ts = get_typestore(store)
        print(store.name,
              ts.hash_rihs01("geometry_msgs/msg/PoseStamped"),
              ts.hash_rihs01("std_msgs/msg/String"))
    ts = get_typestore(Stores.ROS2_JAZZY)
    t = ts.types
    msg = t["geometry_msgs/msg/PoseStamped"](
        header=t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](sec=1766345000, nanosec=123456789),
            frame_id="world"),
        pose=t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=1.25, y=-0.5, z=1.0),
            orientation=t["geometry_msgs/msg/Quaternion"](
                x=0.0, y=0.0, z=0.38268343236508984, w=0.9238795325112867)))
    print("PoseStamped", bytes(ts.serialize_cdr(msg, "geometry_msgs/msg/PoseStamped")).hex())
    text = t["std_msgs/msg/String"](data="following")
    print("String", bytes(ts.serialize_cdr(text, "std_msgs/msg/String")).hex())
    h = xxhash.xxh3_128(TALKER_TOKEN.encode()).intdigest()
    gid = (h & (2**64 - 1)).to_bytes(8, "little") + (h >> 64).to_bytes(8, "little")
    print("talker GID", gid.hex())


if __name__ == "__main__":
    main()
