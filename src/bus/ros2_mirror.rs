//! The flight as ROS 2 topics (`fly --ros2 [ENDPOINT]`, the `zenoh` feature): every
//! drone's estimated pose, its goal and its flight state, published the way
//! `rmw_zenoh_cpp` publishes, so that ROS 2 nodes and tools on that middleware see them.
//!
//! Takes the flight's [`Record`]s as they are produced (the same stream the MCAP writer
//! and the live rerun view read), through a bounded queue that never blocks the control
//! loop, on a thread of its own; hands each on as a sample of one topic:
//! - `/<prefix>/<drone>/pose` (`geometry_msgs/msg/PoseStamped`, frame `world`): every
//!   state estimate the pilot used, i.e. once a control tick;
//! - `/<prefix>/<drone>/goal` (`geometry_msgs/msg/PoseStamped`): the goal's centre at the
//!   flight height, once a second;
//! - `/<prefix>/<drone>/state` (`std_msgs/msg/String`): each phase change as the flight
//!   record words it (`t=3.20s Takeoff → Following`), and the latest again once a
//!   second, so a tool that starts late still learns it.
//!
//! The node (`groundstation`, or `groundstation_<station>` on a shared mission) and
//! every publisher are announced with rmw_zenoh's liveliness tokens, which is how ROS 2
//! builds its graph over Zenoh (`ros2 topic list`, `ros2 node list`); the tokens go when
//! the flight ends. The formats are [`super::ros2`]'s. The session is a Zenoh peer that
//! connects to the endpoint given (by default `tcp/localhost:7447`, where `ros2 run
//! rmw_zenoh_cpp rmw_zenohd` listens), with multicast scouting off, as rmw_zenoh's own
//! sessions are. A router that is not there costs nothing: Zenoh keeps trying, and the
//! flight never waits for it.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::Publisher;
use zenoh::qos::CongestionControl;
use zenoh::Wait;

use super::ros2::{self, MirroredDrone, NodeId, Qos, RosType};
use super::zenoh::ZenohConfig;
use super::BusError;
use crate::record::Record;

/// Where `--ros2` connects when given no endpoint: rmw_zenoh's router (`rmw_zenohd`
/// listens on port 7447, and its sessions connect to `tcp/localhost:7447`, per
/// `DEFAULT_RMW_ZENOH_SESSION_CONFIG.json5`).
pub const DEFAULT_ROUTER: &str = "tcp/localhost:7447";
/// The frame every pose is in (the mocap's world frame).
pub const FRAME_ID: &str = "world";
/// How often the goals and the latest states are said again.
const REPEAT_EVERY: Duration = Duration::from_secs(1);
/// Records the queue holds before new ones are dropped (over 10 s of 16 drones' ticks).
const QUEUE_CAPACITY: usize = 16_384;
/// The QoS every publisher announces: reliable, keep-last 10, the rest rmw_zenoh's
/// defaults. A reliable publisher matches reliable and best-effort subscribers alike.
const QOS: Qos = Qos {
    best_effort: false,
    depth: 10,
};

/// What `--ros2` says.
#[derive(Debug, Clone, PartialEq)]
pub struct Ros2Options {
    /// The ROS domain (`--ros2-domain`; default `$ROS_DOMAIN_ID`, else 0).
    pub domain: u32,
    /// The first chunk of every topic (`--ros2-prefix`, default `groundstation`).
    pub prefix: String,
    /// The node's name.
    pub node: String,
    /// The Zenoh session (by default: connect to [`DEFAULT_ROUTER`]).
    pub zenoh: ZenohConfig,
}

/// What the mirror published.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MirrorStats {
    /// Pose samples.
    pub poses: u64,
    /// State samples.
    pub states: u64,
    /// Records dropped because the queue was full (should be 0).
    pub drops: u64,
    /// Why publishing stopped early, if it did.
    pub failure: Option<String>,
}

impl std::fmt::Display for MirrorStats {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "ROS 2: {} poses, {} states published, {} dropped",
            self.poses, self.states, self.drops
        )?;
        if let Some(e) = &self.failure {
            write!(f, "; stopped early: {e}")?;
        }
        Ok(())
    }
}

/// One topic: its Zenoh publisher, its GID and its next sequence number; its
/// liveliness token lives as long as it does.
struct Topic {
    publisher: Publisher<'static>,
    gid: [u8; 16],
    sequence: i64,
    _token: LivelinessToken,
}

impl Topic {
    fn declare(
        session: &zenoh::Session,
        node: &NodeId,
        entity: u32,
        name: &str,
        ty: RosType,
    ) -> Result<Self, BusError> {
        let transport = |what: &str, e: zenoh::Error| BusError::Transport(format!("{what}: {e}"));
        let token_key = node.publisher_token(entity, name, ty, QOS);
        let publisher = session
            .declare_publisher(ros2::topic_keyexpr(node.domain, name, ty))
            .congestion_control(CongestionControl::Drop)
            .wait()
            .map_err(|e| transport(&format!("ROS 2 publisher {name}"), e))?;
        let token = session
            .liveliness()
            .declare_token(token_key.clone())
            .wait()
            .map_err(|e| transport(&format!("ROS 2 liveliness token of {name}"), e))?;
        Ok(Self {
            publisher,
            gid: gid(&token_key),
            sequence: 1,
            _token: token,
        })
    }

    fn put(&mut self, payload: Vec<u8>) -> Result<(), String> {
        let attachment = ros2::attachment(self.sequence, unix_ns(), &self.gid);
        self.sequence += 1;
        self.publisher
            .put(payload)
            .attachment(attachment.to_vec())
            .wait()
            .map_err(|e| e.to_string())
    }
}

/// A publisher's GID: XXH3-128 of its liveliness token, the low 64 bits first (as
/// rmw_zenoh's `Entity` stores it on a little-endian machine).
pub fn gid(token: &str) -> [u8; 16] {
    let h = xxhash_rust::xxh3::xxh3_128(token.as_bytes());
    let mut out = [0u8; 16];
    out[..8].copy_from_slice(&(h as u64).to_le_bytes());
    out[8..].copy_from_slice(&((h >> 64) as u64).to_le_bytes());
    out
}

/// The wall clock, ns since the UNIX epoch (ROS time).
fn unix_ns() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as i64)
}

/// One drone's three topics and what was last said on them.
struct DroneTopics {
    pose: Topic,
    goal: Topic,
    state: Topic,
    goal_m: [f64; 3],
    last_state: Option<String>,
}

/// The producer's end of the mirror's queue: cheap to clone, never blocks.
#[derive(Clone)]
pub struct Ros2Feed {
    tx: SyncSender<(usize, Record)>,
    drops: Arc<AtomicU64>,
}

impl Ros2Feed {
    /// Queues `record` of drone `drone` (its place in [`Ros2Mirror::start`]'s list);
    /// only estimates and events are kept. A full queue drops (and counts) it.
    pub fn push(&self, drone: usize, record: &Record) {
        if !matches!(record, Record::Estimate { .. } | Record::Event { .. }) {
            return;
        }
        match self.tx.try_send((drone, record.clone())) {
            Ok(()) => {}
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                self.drops.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}

/// A running mirror. Finish it with [`Ros2Mirror::finish`] once the flight is over.
pub struct Ros2Mirror {
    feed: Ros2Feed,
    thread: JoinHandle<MirrorStats>,
    /// The ROS names it publishes under, for the line the CLI prints.
    pub topics: Vec<String>,
}

impl Ros2Mirror {
    /// Opens the Zenoh session, announces the node and its publishers (three per drone)
    /// and starts the publishing thread. Call it outside any current-thread tokio
    /// runtime (Zenoh blocks on its own).
    pub fn start(options: &Ros2Options, drones: &[MirroredDrone]) -> Result<Self, BusError> {
        let names = drones
            .iter()
            .map(|d| ros2::name_token(&d.name))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| BusError::Transport(format!("--ros2: drone {e}")))?;
        let prefix = ros2::name_token(&options.prefix)
            .map_err(|e| BusError::Transport(format!("--ros2-prefix: {e}")))?;
        let node_name = ros2::name_token(&options.node)
            .map_err(|e| BusError::Transport(format!("--ros2 node name: {e}")))?;
        let session = zenoh::open(options.zenoh.zenoh()?)
            .wait()
            .map_err(|e| BusError::Transport(format!("opening the ROS 2 Zenoh session: {e}")))?;
        let node = NodeId {
            domain: options.domain,
            zid: session.zid().to_string(),
            id: 0,
            namespace: "/".into(),
            name: node_name,
        };
        let node_token = session
            .liveliness()
            .declare_token(node.token())
            .wait()
            .map_err(|e| BusError::Transport(format!("ROS 2 node token: {e}")))?;
        let mut entity = 0;
        let mut next = || {
            entity += 1;
            entity
        };
        let mut topics = Vec::new();
        let mut declared = Vec::new();
        for (drone, name) in drones.iter().zip(&names) {
            let base = format!("/{prefix}/{name}");
            let mut topic = |leaf: &str, ty| {
                let full = format!("{base}/{leaf}");
                let t = Topic::declare(&session, &node, next(), &full, ty);
                topics.push(full);
                t
            };
            declared.push(DroneTopics {
                pose: topic("pose", ros2::POSE_STAMPED)?,
                goal: topic("goal", ros2::POSE_STAMPED)?,
                state: topic("state", ros2::STRING)?,
                goal_m: drone.goal_m,
                last_state: None,
            });
        }
        let (tx, rx) = sync_channel(QUEUE_CAPACITY);
        let thread = std::thread::Builder::new()
            .name("ros2-mirror".into())
            .spawn(move || {
                let stats = publish(rx, declared);
                drop(node_token);
                // Undeclaring the tokens is what tells the ROS graph the node is gone:
                // closing the session waits for it to go out.
                let _ = session.close().wait();
                stats
            })
            .map_err(|e| BusError::Transport(format!("ROS 2 publishing thread: {e}")))?;
        Ok(Self {
            feed: Ros2Feed {
                tx,
                drops: Arc::new(AtomicU64::new(0)),
            },
            thread,
            topics,
        })
    }

    /// The queue's producer end, for the record stream's callbacks.
    pub fn feed(&self) -> Ros2Feed {
        self.feed.clone()
    }

    /// Forwards the paced daemon's broadcast stream (one drone's) from a thread of its
    /// own, until every sender is gone.
    pub fn forward_broadcast(
        &self,
        rx: tokio::sync::broadcast::Receiver<Record>,
    ) -> JoinHandle<()> {
        let feed = self.feed.clone();
        let lost = self.feed.drops.clone();
        crate::record::drain_broadcast(
            rx,
            move |r| feed.push(0, &r),
            move |n| {
                lost.fetch_add(n, Ordering::Relaxed);
            },
        )
    }

    /// Closes the queue, waits for what is queued to go out and the tokens to be
    /// withdrawn, and says what was published.
    pub fn finish(self) -> MirrorStats {
        let Self { feed, thread, .. } = self;
        let drops = feed.drops.clone();
        drop(feed);
        let mut stats = thread.join().unwrap_or_else(|_| MirrorStats {
            failure: Some("the ROS 2 publishing thread panicked".into()),
            ..MirrorStats::default()
        });
        stats.drops += drops.load(Ordering::Relaxed);
        stats
    }
}

/// The publishing thread: each record as it comes, the goals and latest states once a
/// second, until the queue closes (its last words: every drone's goal and state).
fn publish(rx: Receiver<(usize, Record)>, mut drones: Vec<DroneTopics>) -> MirrorStats {
    let mut stats = MirrorStats::default();
    let mut last_repeat: Option<Instant> = None;
    let result = (|| -> Result<(), String> {
        loop {
            if last_repeat.is_none_or(|t| t.elapsed() >= REPEAT_EVERY) {
                repeat(&mut drones, &mut stats)?;
                last_repeat = Some(Instant::now());
            }
            let (i, record) = match rx.recv_timeout(Duration::from_millis(100)) {
                Ok(item) => item,
                Err(RecvTimeoutError::Timeout) => continue,
                Err(RecvTimeoutError::Disconnected) => return repeat(&mut drones, &mut stats),
            };
            let Some(d) = drones.get_mut(i) else { continue };
            match record {
                Record::Estimate { estimate, .. } => {
                    let payload = ros2::pose_stamped(
                        unix_ns(),
                        FRAME_ID,
                        estimate.position_m,
                        estimate.quat_xyzw,
                    );
                    d.pose.put(payload)?;
                    stats.poses += 1;
                }
                Record::Event { event } => {
                    let text = event.to_string();
                    d.state.put(ros2::string(&text))?;
                    d.last_state = Some(text);
                    stats.states += 1;
                }
                _ => {}
            }
        }
    })();
    stats.failure = result.err();
    stats
}

/// Says every drone's goal and latest state again.
fn repeat(drones: &mut [DroneTopics], stats: &mut MirrorStats) -> Result<(), String> {
    for d in drones {
        let goal = ros2::pose_stamped(unix_ns(), FRAME_ID, d.goal_m, [0.0, 0.0, 0.0, 1.0]);
        d.goal.put(goal)?;
        if let Some(text) = &d.last_state {
            d.state.put(ros2::string(text))?;
            stats.states += 1;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_gid_is_xxh3_128_of_the_token_low_half_first() {
        // benches/peer/ros2_golden.py: stock XXH3-128 (PyPI `xxhash`) of the talker's
        // token in rmw_zenoh's design document.
        let token = "@ros2_lv/0/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/\
                     std_msgs::msg::dds_::String_/\
                     RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,";
        let hex: String = gid(token).iter().map(|b| format!("{b:02x}")).collect();
        assert_eq!(hex, "eb85fa883b7846dc448a4501890ad062");
    }
}
