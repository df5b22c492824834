//! The swarm as ROS 2 sees it: what a ground station puts on a Zenoh network so that
//! nodes on `rmw_zenoh_cpp` (ROS 2's Zenoh middleware) and its tools (`ros2 topic list`,
//! `ros2 topic echo`, rviz2) find every drone's pose, goal and flight state.
//!
//! Takes names (the ROS domain, a topic prefix, the drones) and values (a pose, a line
//! of text); hands on the bytes and key expressions `rmw_zenoh_cpp` reads. This module
//! is only those formats, so the default build tests them; the publisher that puts them
//! on a Zenoh session is `bus::ros2_mirror` (the `zenoh` feature). Each format below
//! cites where it is defined; facts, not code, were taken from these sources:
//! - rmw_zenoh's design (`docs/design.md`) and `rmw_zenoh_cpp/src/detail/liveliness_utils.cpp`
//!   (ros2/rmw_zenoh, the same in the Jazzy, Kilted and Rolling branches): the topic key
//!   `<domain>/<topic without its leading slash>/<type>/<type hash>`; the graph's
//!   liveliness tokens `@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<kind>/<enclave>/
//!   <namespace>/<node>[/<topic>/<type>/<hash>/<qos>]`, with every `/` inside a chunk
//!   written `%`, an unset enclave `%`, and the QoS chunk leaving empty what equals
//!   rmw_zenoh's default (reliable, volatile, keep-last 42, infinite deadline, lifespan
//!   and lease, automatic liveliness);
//! - `rmw_zenoh_cpp/src/detail/attachment_helpers.cpp` since rmw_zenoh 0.6.0 ("Change
//!   serialization format in attachment_helpers.cpp (#601)"): every sample carries an
//!   attachment of its sequence number (i64, from 1 per publisher), its source time
//!   (i64 ns since the UNIX epoch) and its publisher's GID (16 bytes), in zenoh-ext's
//!   serializer: little-endian integers, the array as a LEB128 length and its bytes;
//!   a sample without one is dropped by the subscriber;
//! - the GID is XXH3-128 of the publisher's liveliness token, the low 64 bits first
//!   (`liveliness_utils.cpp`, `Entity`; its `simplified_xxhash3.cpp` is XXH3 with the
//!   default secret);
//! - the payload is the message in CDR (OMG XCDR1, little-endian, encapsulation
//!   `00 01 00 00`, fields aligned to their size from after the encapsulation), as
//!   Fast-CDR writes it; the type hashes (REP-2011 `RIHS01`) and the golden bytes of
//!   the tests were computed with `rosbags` 0.11.9 (`benches/peer/ros2_golden.py`), whose
//!   Jazzy, Kilted and Lyrical type stores agree on both.

/// One drone, as its topics name it.
#[derive(Debug, Clone, PartialEq)]
pub struct MirroredDrone {
    /// Its name in the flight (a swarm file's `name`, or the mocap object's for one drone).
    pub name: String,
    /// Its goal's centre at the flight height, m.
    pub goal_m: [f64; 3],
}

/// A ROS 2 message type as rmw_zenoh names it on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RosType {
    /// The DDS-style type name (`<package>::msg::dds_::<Name>_`).
    pub dds_name: &'static str,
    /// Its REP-2011 type hash (`RIHS01_` and 64 lowercase hex digits).
    pub hash: &'static str,
}

/// `geometry_msgs/msg/PoseStamped`.
pub const POSE_STAMPED: RosType = RosType {
    dds_name: "geometry_msgs::msg::dds_::PoseStamped_",
    hash: "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8",
};

/// `std_msgs/msg/String`.
pub const STRING: RosType = RosType {
    dds_name: "std_msgs::msg::dds_::String_",
    hash: "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
};

/// The QoS a publisher announces in its liveliness token (the rest is rmw_zenoh's
/// default: volatile, infinite deadline, lifespan and lease, automatic liveliness).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// Best effort rather than reliable.
    pub best_effort: bool,
    /// Keep-last depth.
    pub depth: usize,
}

/// rmw_zenoh's default keep-last depth (`qos.cpp`), left out of the token when used.
const DEFAULT_DEPTH: usize = 42;
/// `rmw_qos_reliability_policy_e::RMW_QOS_POLICY_RELIABILITY_BEST_EFFORT` (rmw/types.h).
const RELIABILITY_BEST_EFFORT: u8 = 2;

impl Qos {
    /// The token's QoS chunk:
    /// `<reliability>:<durability>:<history>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:<liveliness>,<lease s>,<ns>`.
    pub fn chunk(&self) -> String {
        let reliability = if self.best_effort {
            RELIABILITY_BEST_EFFORT.to_string()
        } else {
            String::new()
        };
        let depth = if self.depth == DEFAULT_DEPTH {
            String::new()
        } else {
            self.depth.to_string()
        };
        format!("{reliability}::,{depth}:,:,:,,")
    }
}

/// `name` with every `/` written `%` (rmw_zenoh's `mangle_name`): a ROS name as one
/// chunk of a key expression.
fn mangle(name: &str) -> String {
    name.replace('/', "%")
}

/// The key expression a topic's samples go on:
/// `<domain>/<topic without its leading and trailing slash>/<type>/<hash>`.
pub fn topic_keyexpr(domain: u32, topic: &str, ty: RosType) -> String {
    let inner = topic.strip_prefix('/').unwrap_or(topic);
    let inner = inner.strip_suffix('/').unwrap_or(inner);
    format!("{domain}/{inner}/{}/{}", ty.dds_name, ty.hash)
}

/// A node of the ROS graph, as its entities' liveliness tokens name it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NodeId {
    /// The ROS domain (`ROS_DOMAIN_ID`).
    pub domain: u32,
    /// The Zenoh session's id, as its `Display` writes it (lowercase hex).
    pub zid: String,
    /// The node's id in its session (rmw_zenoh counts a context's entities from 0).
    pub id: u32,
    /// Its namespace (`/` for none).
    pub namespace: String,
    /// Its name.
    pub name: String,
}

impl NodeId {
    /// The chunks every token of this node starts with, up to `kind`.
    fn prefix(&self, entity: u32, kind: &str) -> String {
        format!(
            "@ros2_lv/{}/{}/{}/{entity}/{kind}/%/{}/{}",
            self.domain,
            self.zid,
            self.id,
            mangle(&self.namespace),
            mangle(&self.name)
        )
    }

    /// The node's own liveliness token (its entity id is its node id).
    pub fn token(&self) -> String {
        self.prefix(self.id, "NN")
    }

    /// The liveliness token of publisher `entity` of this node on `topic`.
    pub fn publisher_token(&self, entity: u32, topic: &str, ty: RosType, qos: Qos) -> String {
        format!(
            "{}/{}/{}/{}/{}",
            self.prefix(entity, "MP"),
            mangle(topic),
            ty.dds_name,
            ty.hash,
            qos.chunk()
        )
    }
}

/// The attachment of one sample: sequence number, source time (ns since the UNIX
/// epoch) and the publisher's GID, 33 bytes.
pub fn attachment(sequence: i64, source_ns: i64, gid: &[u8; 16]) -> [u8; 33] {
    let mut out = [0u8; 33];
    out[0..8].copy_from_slice(&sequence.to_le_bytes());
    out[8..16].copy_from_slice(&source_ns.to_le_bytes());
    out[16] = 16; // LEB128 of the array's length
    out[17..33].copy_from_slice(gid);
    out
}

/// A ROS name token for `name` (a swarm file's drone or station name,
/// `[A-Za-z0-9_-]+`): `-` becomes `_`, since ROS names allow only letters, digits and
/// underscores; a token may not start with a digit.
pub fn name_token(name: &str) -> Result<String, String> {
    let token: String = name
        .chars()
        .map(|c| if c == '-' { '_' } else { c })
        .collect();
    if token.is_empty() || !token.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
        return Err(format!(
            "\"{name}\" cannot be a ROS 2 name (letters, digits, '_' and '-' only)"
        ));
    }
    if token.starts_with(|c: char| c.is_ascii_digit()) {
        return Err(format!(
            "\"{name}\" cannot be a ROS 2 name: a name may not start with a digit"
        ));
    }
    Ok(token)
}

/// A CDR (XCDR1, little-endian) message being written.
struct Cdr {
    bytes: Vec<u8>,
}

impl Cdr {
    /// The encapsulation header of little-endian plain CDR.
    fn new() -> Self {
        Self {
            bytes: vec![0x00, 0x01, 0x00, 0x00],
        }
    }

    /// Pads to `n` bytes from the end of the encapsulation.
    fn align(&mut self, n: usize) {
        while !(self.bytes.len() - 4).is_multiple_of(n) {
            self.bytes.push(0);
        }
    }

    fn u32(&mut self, v: u32) {
        self.align(4);
        self.bytes.extend_from_slice(&v.to_le_bytes());
    }

    fn i32(&mut self, v: i32) {
        self.align(4);
        self.bytes.extend_from_slice(&v.to_le_bytes());
    }

    fn f64(&mut self, v: f64) {
        self.align(8);
        self.bytes.extend_from_slice(&v.to_le_bytes());
    }

    /// A string: its length with the NUL, its bytes, the NUL.
    fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.bytes.extend_from_slice(s.as_bytes());
        self.bytes.push(0);
    }

    /// `builtin_interfaces/msg/Time` (`sec`: i32, `nanosec`: u32) of `unix_ns`.
    fn time(&mut self, unix_ns: i64) {
        self.i32(unix_ns.div_euclid(1_000_000_000) as i32);
        self.u32(unix_ns.rem_euclid(1_000_000_000) as u32);
    }
}

/// `geometry_msgs/msg/PoseStamped` in CDR: the header (stamp, frame), then the position
/// and the orientation (x, y, z, w).
pub fn pose_stamped(
    unix_ns: i64,
    frame_id: &str,
    position: [f64; 3],
    quat_xyzw: [f64; 4],
) -> Vec<u8> {
    let mut cdr = Cdr::new();
    cdr.time(unix_ns);
    cdr.string(frame_id);
    for v in position.into_iter().chain(quat_xyzw) {
        cdr.f64(v);
    }
    cdr.bytes
}

/// `std_msgs/msg/String` in CDR.
pub fn string(text: &str) -> Vec<u8> {
    let mut cdr = Cdr::new();
    cdr.string(text);
    cdr.bytes
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hex(bytes: &[u8]) -> String {
        bytes.iter().map(|b| format!("{b:02x}")).collect()
    }

    #[test]
    fn a_pose_stamped_is_the_bytes_rosbags_writes() {
        // benches/peer/ros2_golden.py: stamp 1766345000.123456789 s, frame "world",
        // position (1.25, -0.5, 1.0), 45° about z.
        let bytes = pose_stamped(
            1_766_345_000_123_456_789,
            "world",
            [1.25, -0.5, 1.0],
            [0.0, 0.0, 0.382_683_432_365_089_84, 0.923_879_532_511_286_7],
        );
        assert_eq!(
            hex(&bytes),
            "000100002849486915cd5b0706000000776f726c6400000000000000000000000000f43f\
             000000000000e0bf000000000000f03f0000000000000000000000000000000064a9aea6\
             e27dd83f468d32cf6b90ed3f"
        );
    }

    #[test]
    fn a_string_is_the_bytes_rosbags_writes() {
        assert_eq!(
            hex(&string("following")),
            "000100000a000000666f6c6c6f77696e6700"
        );
    }

    #[test]
    fn a_stamp_before_the_epoch_keeps_its_nanoseconds_positive() {
        let bytes = pose_stamped(-1, "", [0.0; 3], [0.0, 0.0, 0.0, 1.0]);
        assert_eq!(&bytes[4..8], &(-1i32).to_le_bytes());
        assert_eq!(&bytes[8..12], &999_999_999u32.to_le_bytes());
    }

    #[test]
    fn the_talker_of_rmw_zenohs_design_gets_its_token_and_key_back() {
        // docs/design.md's example of demo_nodes_cpp's talker (depth 7, the rest default).
        let node = NodeId {
            domain: 0,
            zid: "8b20917502ee955ac4476e0266340d5c".into(),
            id: 0,
            namespace: "/".into(),
            name: "talker".into(),
        };
        let qos = Qos {
            best_effort: false,
            depth: 7,
        };
        assert_eq!(
            node.publisher_token(10, "/chatter", STRING, qos),
            "@ros2_lv/0/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/\
             std_msgs::msg::dds_::String_/\
             RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,"
        );
        assert_eq!(
            topic_keyexpr(0, "/chatter", STRING),
            "0/chatter/std_msgs::msg::dds_::String_/\
             RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
        );
        let listener = NodeId {
            zid: "aac3178e146ba6f1fc6e6a4085e77f21".into(),
            name: "listener".into(),
            ..node
        };
        assert_eq!(
            listener.token(),
            "@ros2_lv/0/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
        );
    }

    #[test]
    fn a_namespaced_topic_keeps_its_inner_slashes_in_the_key_and_mangles_them_in_the_token() {
        let node = NodeId {
            domain: 7,
            zid: "1".into(),
            id: 3,
            namespace: "/lab".into(),
            name: "groundstation".into(),
        };
        let qos = Qos {
            best_effort: true,
            depth: DEFAULT_DEPTH,
        };
        assert_eq!(
            node.publisher_token(4, "/lab/cf1/pose", POSE_STAMPED, qos),
            format!(
                "@ros2_lv/7/1/3/4/MP/%/%lab/groundstation/%lab%cf1%pose/{}/{}/2::,:,:,:,,",
                POSE_STAMPED.dds_name, POSE_STAMPED.hash
            )
        );
        assert_eq!(
            topic_keyexpr(7, "/lab/cf1/pose", POSE_STAMPED),
            format!(
                "7/lab/cf1/pose/{}/{}",
                POSE_STAMPED.dds_name, POSE_STAMPED.hash
            )
        );
    }

    #[test]
    fn the_attachment_is_two_little_endian_integers_and_a_length_prefixed_gid() {
        let gid: [u8; 16] = std::array::from_fn(|i| i as u8 + 0xA0);
        let a = attachment(1, 0x0102_0304_0506_0708, &gid);
        assert_eq!(a.len(), 33);
        assert_eq!(&a[0..8], &[1, 0, 0, 0, 0, 0, 0, 0]);
        assert_eq!(&a[8..16], &[8, 7, 6, 5, 4, 3, 2, 1]);
        assert_eq!(a[16], 16);
        assert_eq!(&a[17..], &gid);
    }

    #[test]
    fn swarm_names_become_ros_names_or_are_refused_in_one_line() {
        assert_eq!(name_token("cf-1").as_deref(), Ok("cf_1"));
        assert_eq!(name_token("east").as_deref(), Ok("east"));
        for bad in ["1cf", "", "a b", "a/b"] {
            let e = name_token(bad).expect_err(bad);
            assert!(!e.contains('\n') && e.contains("ROS 2"), "{e}");
        }
    }
}
