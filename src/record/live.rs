//! The live rerun view of a flight (`fly --rerun [TARGET]`).
//!
//! Takes the flight's [`Record`]s as they are produced (the lock-step runner's callback
//! or the paced daemon's broadcast stream) and hands them, through a bounded queue that
//! never blocks the control loop, to a thread of its own that logs them with the same
//! [`super::rrd::RrdLogger`] as `replay --rrd`: the static scene once, then each tick as
//! it completes, on the same `flight_time` timeline. The target is a running viewer
//! (its gRPC URL, rerun's `connect`) or an `.rrd` file written as the flight goes.
//! Records that find the queue full are dropped and counted (there should be none). A
//! viewer that is not listening costs a one-line warning, never the flight. Without the
//! `rerun` feature every target is refused with a one-line reason.

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::Arc;
use std::thread::JoinHandle;

use super::{LoggedCounts, RecordError, RunMetadata};
use crate::field::Field;
use crate::record::Record;
use crate::scene::Scene;

/// rerun's default viewer URL (`re_sdk::DEFAULT_CONNECT_URL` of rerun 0.36: the viewer's
/// gRPC proxy on port 9876), what `--rerun` without a target connects to.
pub const DEFAULT_VIEWER_URL: &str = "rerun+http://127.0.0.1:9876/proxy";
/// Records the queue holds before new ones are dropped: over 20 s of a 100 Hz flight's
/// ≈25 records a tick, so the static scene (mesh, streamlines) can be logged first.
const QUEUE_CAPACITY: usize = 65_536;
/// How long the end of a flight waits for a viewer to take the last data, s.
#[cfg_attr(not(feature = "rerun"), allow(dead_code))]
const VIEWER_FLUSH_TIMEOUT_S: f64 = 3.0;
/// How long the start of a flight waits to see whether a viewer listens, s.
#[cfg_attr(not(feature = "rerun"), allow(dead_code))]
const VIEWER_PROBE_TIMEOUT_S: f64 = 0.5;

/// Where `fly --rerun` sends the flight.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RerunTarget {
    /// A running viewer, by its gRPC URL (`rerun+http://HOST:PORT/proxy`).
    Viewer(String),
    /// An `.rrd` file written as the flight goes.
    File(PathBuf),
}

impl RerunTarget {
    /// A path ending in `.rrd` is a file; anything else must be a viewer URL. Fails with
    /// a one-line reason, also when this build has no rerun support.
    pub fn parse(text: &str) -> Result<Self, String> {
        if !cfg!(feature = "rerun") {
            return Err(
                "--rerun: this build has no rerun support (build with --features rerun)".into(),
            );
        }
        if text.ends_with(".rrd") {
            return Ok(Self::File(PathBuf::from(text)));
        }
        check_viewer_url(text)?;
        Ok(Self::Viewer(text.to_string()))
    }

    fn label(&self) -> PathBuf {
        match self {
            Self::Viewer(url) => PathBuf::from(url),
            Self::File(path) => path.clone(),
        }
    }
}

impl std::fmt::Display for RerunTarget {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Viewer(url) => write!(f, "viewer {url}"),
            Self::File(path) => write!(f, "{}", path.display()),
        }
    }
}

impl std::str::FromStr for RerunTarget {
    type Err = String;

    fn from_str(text: &str) -> Result<Self, String> {
        Self::parse(text)
    }
}

/// What [`LiveRerun::finish`] reports.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LiveStats {
    /// Where the flight went.
    pub target: String,
    /// What was logged.
    pub logged: LoggedCounts,
    /// Records dropped because the queue was full or the logger had stopped (should be 0).
    pub drops: u64,
}

impl std::fmt::Display for LiveStats {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "rerun {}: {} records, {} ticks, {} poses, {} dropped",
            self.target, self.logged.records, self.logged.ticks, self.logged.poses, self.drops
        )
    }
}

/// The producer's end of the queue: never blocks.
#[derive(Clone)]
struct Feed {
    tx: SyncSender<Record>,
    drops: Arc<AtomicU64>,
}

impl Feed {
    fn push(&self, record: Record) {
        match self.tx.try_send(record) {
            Ok(()) => {}
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                self.drops.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}

type LoggerThread = JoinHandle<Result<LoggedCounts, RecordError>>;

/// A running live view. Finish it with [`LiveRerun::finish`] once the flight is over.
pub struct LiveRerun {
    feed: Feed,
    thread: LoggerThread,
    target: RerunTarget,
}

impl LiveRerun {
    /// Opens `target` and starts the logger thread, which first logs the static scene
    /// of `metadata`'s room and `field` over `scene`. A viewer that does not answer
    /// gives a warning on stderr and `Ok(None)`: the flight goes on without it. A file
    /// that cannot be created is an error.
    pub fn start(
        target: &RerunTarget,
        metadata: &RunMetadata,
        field: &Field,
        scene: &Scene,
    ) -> Result<Option<Self>, RecordError> {
        let (tx, rx) = sync_channel(QUEUE_CAPACITY);
        let Some(thread) = spawn_logger(target, metadata, field, scene, rx)? else {
            return Ok(None);
        };
        Ok(Some(Self {
            feed: Feed {
                tx,
                drops: Arc::new(AtomicU64::new(0)),
            },
            thread,
            target: target.clone(),
        }))
    }

    /// Queues `record`; drops (and counts) it if the queue is full or the logger stopped.
    pub fn push(&self, record: Record) {
        self.feed.push(record);
    }

    /// Forwards the paced daemon's broadcast stream into the queue from a thread of its
    /// own, until every sender is gone; records the broadcast overwrote count as drops.
    pub fn forward_broadcast(
        &self,
        rx: tokio::sync::broadcast::Receiver<Record>,
    ) -> JoinHandle<()> {
        let feed = self.feed.clone();
        let drops = self.feed.drops.clone();
        super::drain_broadcast(
            rx,
            move |r| feed.push(r),
            move |n| {
                drops.fetch_add(n, Ordering::Relaxed);
            },
        )
    }

    /// Records dropped so far.
    pub fn drops(&self) -> u64 {
        self.feed.drops.load(Ordering::Relaxed)
    }

    /// Closes the queue, waits for the logger to log what is queued and flush its sink,
    /// and says what it logged.
    pub fn finish(self) -> Result<LiveStats, RecordError> {
        let Self {
            feed,
            thread,
            target,
        } = self;
        let drops = feed.drops.clone();
        drop(feed);
        let logged = thread.join().map_err(|_| RecordError::Rerun {
            path: target.label(),
            reason: "the live logger thread panicked".into(),
        })??;
        Ok(LiveStats {
            target: target.to_string(),
            logged,
            drops: drops.load(Ordering::Relaxed),
        })
    }
}

#[cfg(feature = "rerun")]
fn check_viewer_url(text: &str) -> Result<(), String> {
    proxy_uri(text).map(|_| ())
}

#[cfg(not(feature = "rerun"))]
fn check_viewer_url(_text: &str) -> Result<(), String> {
    Err("--rerun: this build has no rerun support (build with --features rerun)".into())
}

#[cfg(feature = "rerun")]
fn proxy_uri(text: &str) -> Result<rerun::external::re_uri::ProxyUri, String> {
    use rerun::external::re_uri::RedapUri;
    let bad = |why: String| {
        format!(
            "--rerun {text:?}: expected a path ending in .rrd or a viewer URL like \
             {DEFAULT_VIEWER_URL} ({why})"
        )
    };
    match text.parse::<RedapUri>() {
        Ok(RedapUri::Proxy(uri)) => Ok(uri),
        Ok(_) => Err(bad("not a /proxy endpoint".into())),
        Err(e) => Err(bad(e.to_string())),
    }
}

/// Whether something accepts TCP connections at the viewer URL's host and port.
#[cfg(feature = "rerun")]
fn viewer_listens(url: &str) -> Result<(), String> {
    use std::net::{TcpStream, ToSocketAddrs};
    let uri = proxy_uri(url)?;
    let authority = format!("{}:{}", uri.origin.host, uri.origin.port);
    let addrs = authority
        .to_socket_addrs()
        .map_err(|e| format!("{authority}: {e}"))?;
    let timeout = std::time::Duration::from_secs_f64(VIEWER_PROBE_TIMEOUT_S);
    let mut last = format!("{authority}: no address");
    for addr in addrs {
        match TcpStream::connect_timeout(&addr, timeout) {
            Ok(_) => return Ok(()),
            Err(e) => last = format!("{addr}: {e}"),
        }
    }
    Err(last)
}

#[cfg(feature = "rerun")]
fn spawn_logger(
    target: &RerunTarget,
    metadata: &RunMetadata,
    field: &Field,
    scene: &Scene,
    rx: Receiver<Record>,
) -> Result<Option<LoggerThread>, RecordError> {
    use super::rrd::{RrdLogger, StaticScene};
    use std::time::Duration;
    let label = target.label();
    let err = |e: &dyn std::fmt::Display| RecordError::Rerun {
        path: label.clone(),
        reason: e.to_string(),
    };
    let (rec, flush_timeout) = match target {
        RerunTarget::File(path) => {
            if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(dir).map_err(|e| RecordError::io(dir, e))?;
            }
            let rec = RrdLogger::builder().save(path).map_err(|e| err(&e))?;
            (rec, None)
        }
        RerunTarget::Viewer(url) => {
            if let Err(why) = viewer_listens(url) {
                eprintln!(
                    "warning: no rerun viewer at {url} ({why}); flying without the live view \
                     (start one with `rerun`)"
                );
                return Ok(None);
            }
            let rec = RrdLogger::builder()
                .connect_grpc_opts(url.as_str())
                .map_err(|e| err(&e))?;
            (rec, Some(Duration::from_secs_f64(VIEWER_FLUSH_TIMEOUT_S)))
        }
    };
    let outline = metadata.scene.clone();
    let field = field.clone();
    let scene = scene.clone();
    let thread = std::thread::Builder::new()
        .name("rerun-live".into())
        .spawn(move || {
            let mut logger = RrdLogger::new(
                rec,
                label,
                StaticScene {
                    outline: outline.as_ref(),
                    field: Some((&field, &scene)),
                },
            )?;
            while let Ok(record) = rx.recv() {
                logger.log(&record)?;
            }
            logger.finish(flush_timeout)
        })
        .map_err(|e| RecordError::io(&target.label(), e))?;
    Ok(Some(thread))
}

#[cfg(not(feature = "rerun"))]
fn spawn_logger(
    target: &RerunTarget,
    _metadata: &RunMetadata,
    _field: &Field,
    _scene: &Scene,
    _rx: Receiver<Record>,
) -> Result<Option<LoggerThread>, RecordError> {
    Err(RecordError::Rerun {
        path: target.label(),
        reason: "this build has no rerun support (build with --features rerun)".into(),
    })
}

#[cfg(all(test, feature = "rerun"))]
mod tests {
    use super::*;

    #[test]
    fn the_default_viewer_url_is_rerun_s_own() {
        assert_eq!(DEFAULT_VIEWER_URL, rerun::DEFAULT_CONNECT_URL);
    }

    #[test]
    fn targets_are_rrd_files_or_viewer_urls() {
        assert_eq!(
            RerunTarget::parse("out/flight.rrd"),
            Ok(RerunTarget::File(PathBuf::from("out/flight.rrd")))
        );
        assert_eq!(
            RerunTarget::parse(DEFAULT_VIEWER_URL),
            Ok(RerunTarget::Viewer(DEFAULT_VIEWER_URL.into()))
        );
        let bad = RerunTarget::parse("flight.mcap").expect_err("neither a file nor a URL");
        assert!(bad.contains(".rrd") && !bad.contains('\n'), "{bad}");
        assert!(RerunTarget::parse("rerun+http://127.0.0.1:9876/catalog").is_err());
    }

    #[test]
    fn a_closed_port_is_no_viewer() {
        // A port nothing listens on: bind one, then close it.
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free port")
            .port();
        let url = format!("rerun+http://127.0.0.1:{port}/proxy");
        let why = viewer_listens(&url).expect_err("nothing listens");
        assert!(why.contains(&port.to_string()), "{why}");
        let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("binds");
        let port = listener.local_addr().expect("bound").port();
        assert_eq!(
            viewer_listens(&format!("rerun+http://127.0.0.1:{port}/proxy")),
            Ok(())
        );
    }
}
