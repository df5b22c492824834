//! One driver thread per Crazyradio, shared by every link on it: several Crazyflies on
//! one dongle, each with its own address (and, if need be, channel and data rate).
//!
//! A dongle talks to one address at a time, so the links on it take turns: the thread
//! goes round its links, one transaction each per round, and retunes the dongle to a
//! link before its transaction. crazyradio 0.7.0 keeps the channel, data rate and
//! address it last set and skips the USB control transfer when they are unchanged
//! (`Crazyradio::set_cache_settings`, on by default), and on a Crazyradio 2.0 it puts
//! them in each packet's header instead (inline mode, which its `reset` turns on where
//! the firmware has it), so retuning costs a control transfer per switch only on an
//! older dongle. This is what crazyflie-link's shared radio does for its connections
//! (`SharedCrazyradio::send_packet(channel, address, …)` in crazyradio-rs), with our
//! session and safelink in charge of each link, as in [`super::super::driver`].
//!
//! The dongle's USB schedule is the bound: one transaction a millisecond on a
//! full-speed device ([`crate::link::air::AIR_MIN_PERIOD`]), shared by its links, so with
//! `n` drones on one dongle each gets a transaction every `n` ms. A link joins between
//! rounds (its safelink negotiation runs then, holding the others for its few
//! transactions) and leaves when it is dropped; the last to leave stops the thread and
//! closes the dongle.
//!
//! `radio://N/…` links share dongle `N`; `radio+udp://…?dongle=N` links share an
//! emulated dongle ([`AirSet`]), whose transactions go to each link's own
//! `groundstation sitl --air` socket under the same one-a-millisecond schedule.

use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc as std_mpsc;
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

use tokio::sync::mpsc;

use super::{lock, Clock, Shared, EARLY_CONSOLE_PACKETS, USB_ERROR_BACKOFF_S};
use crate::link::air::{pace_transaction, UdpAir};
use crate::link::crtp::{Packet as CrtpPacket, PORT_CONSOLE};
use crate::link::driver::{Driver, Transceiver};
use crate::link::LinkError;

/// Where one link's transactions go on its dongle.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(super) enum Tuning {
    /// A Crazyradio's channel (0–125), data rate (0 = 250K, 1 = 1M, 2 = 2M) and address.
    Radio {
        channel: u8,
        datarate: u8,
        address: [u8; 5],
    },
    /// An emulated dongle: this drone's `sitl --air` socket.
    Air(SocketAddr),
}

/// A transceiver several links share, retuned to a link before each of its
/// transactions.
pub(super) trait SharedTransceiver: Transceiver + Send {
    /// Points the next transactions at `tuning`.
    fn tune(&mut self, tuning: &Tuning) -> Result<(), LinkError>;
    /// Puts `packet` on the broadcast address ([`crate::link::air::BROADCAST_ADDRESS`]) of the channel
    /// `like` is on, acks off: one try, heard by every Crazyflie there.
    fn broadcast(&mut self, like: &Tuning, packet: &[u8]) -> Result<(), LinkError>;
}

/// Which dongle a link is on.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub(super) enum HubKey {
    /// `radio://N/…`: Crazyradio number `N`.
    Dongle(usize),
    /// `radio+udp://…?dongle=N`: emulated dongle `N`.
    Air(usize),
    /// `radio+udp://…` without `dongle=`: an emulated dongle of this link's own.
    Own(u64),
}

impl HubKey {
    /// A key no other link has.
    pub(super) fn own() -> Self {
        static NEXT: AtomicU64 = AtomicU64::new(0);
        Self::Own(NEXT.fetch_add(1, Ordering::Relaxed))
    }
}

/// An emulated dongle: a [`UdpAir`] per drone it is tuned to, one transaction a
/// millisecond across all of them (the one USB device's schedule).
#[derive(Debug)]
pub(super) struct AirSet {
    airs: Vec<(SocketAddr, UdpAir)>,
    current: Option<usize>,
    reply_timeout: Duration,
    last_start: Option<Instant>,
}

impl AirSet {
    /// No drone yet; each reply waited for at most `reply_timeout` per try.
    pub(super) fn new(reply_timeout: Duration) -> Self {
        Self {
            airs: Vec::new(),
            current: None,
            reply_timeout,
            last_start: None,
        }
    }
}

impl Transceiver for AirSet {
    fn transact(&mut self, packet: &[u8]) -> Result<Option<Vec<u8>>, LinkError> {
        let air = self
            .current
            .and_then(|i| self.airs.get_mut(i))
            .ok_or_else(|| LinkError::Io("emulated dongle not tuned".into()))?;
        pace_transaction(&mut self.last_start);
        air.1.transact(packet)
    }
}

impl SharedTransceiver for AirSet {
    fn broadcast(&mut self, _like: &Tuning, packet: &[u8]) -> Result<(), LinkError> {
        // One transmission on the air, heard by every drone on the emulated dongle.
        pace_transaction(&mut self.last_start);
        for (_, air) in &mut self.airs {
            air.broadcast(packet)?;
        }
        Ok(())
    }

    fn tune(&mut self, tuning: &Tuning) -> Result<(), LinkError> {
        let Tuning::Air(addr) = tuning else {
            return Err(LinkError::Io("an emulated dongle tuned to a radio".into()));
        };
        let at = match self.airs.iter().position(|(a, _)| a == addr) {
            Some(i) => i,
            None => {
                self.airs
                    .push((*addr, UdpAir::connect(*addr, self.reply_timeout)?));
                self.airs.len() - 1
            }
        };
        self.current = Some(at);
        Ok(())
    }
}

/// What a link asks of its dongle's thread to join it.
pub(super) struct Join {
    pub(super) tuning: Tuning,
    pub(super) timeout_s: f64,
    pub(super) safelink: bool,
    pub(super) clock: Clock,
}

/// A link's part of its dongle's thread, once joined.
pub(super) struct Joined {
    /// The link's session and what the thread keeps for it.
    pub(super) shared: Arc<Mutex<Shared>>,
    /// The drone's packets.
    pub(super) downlink: mpsc::UnboundedReceiver<Vec<u8>>,
    /// Set to leave.
    pub(super) stop: Arc<AtomicBool>,
    /// Set by the thread once the link is no longer on the air.
    pub(super) gone: Arc<AtomicBool>,
}

/// A running dongle thread: where joins go.
struct Hub {
    joins: std_mpsc::Sender<(Join, std_mpsc::Sender<Result<Joined, LinkError>>)>,
}

fn hubs() -> &'static Mutex<HashMap<HubKey, Hub>> {
    static HUBS: OnceLock<Mutex<HashMap<HubKey, Hub>>> = OnceLock::new();
    HUBS.get_or_init(|| Mutex::new(HashMap::new()))
}

fn lock_hubs() -> std::sync::MutexGuard<'static, HashMap<HubKey, Hub>> {
    hubs()
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// Joins the link `join` describes to the thread of dongle `key`, starting the thread
/// on the transceiver `open` makes if none runs; blocks until the link's connection is
/// up (its safelink negotiated) or failed.
pub(super) fn join<F>(key: HubKey, open: F, join: Join) -> Result<Joined, LinkError>
where
    F: FnOnce() -> Result<Box<dyn SharedTransceiver>, LinkError>,
{
    let (reply_tx, reply_rx) = std_mpsc::channel();
    {
        let mut hubs = lock_hubs();
        let mut request = Some((join, reply_tx));
        if let Some(hub) = hubs.get(&key) {
            // A thread that has stopped leaves its entry until it removes it (under this
            // lock), so a failed send only means it crashed.
            if let Err(std_mpsc::SendError(back)) = hub.joins.send(request.take().expect("once")) {
                request = Some(back);
            }
        }
        if let Some(request) = request {
            let radio = open()?;
            let (joins_tx, joins_rx) = std_mpsc::channel();
            let _ = joins_tx.send(request);
            let thread_key = key.clone();
            std::thread::Builder::new()
                .name("crazyradio".into())
                .spawn(move || run_hub(&thread_key, radio, &joins_rx))
                .map_err(|e| LinkError::Io(e.to_string()))?;
            hubs.insert(key, Hub { joins: joins_tx });
        }
    }
    reply_rx
        .recv()
        .map_err(|_| LinkError::Io("the Crazyradio thread stopped".into()))?
}

/// One link on the dongle.
struct Slot {
    tuning: Tuning,
    timeout_s: f64,
    safelink: bool,
    shared: Arc<Mutex<Shared>>,
    downlink: mpsc::UnboundedSender<Vec<u8>>,
    clock: Clock,
    stop: Arc<AtomicBool>,
    gone: Arc<AtomicBool>,
}

impl Slot {
    /// This link's next transaction (or, its connection dead, a new connection).
    fn transact_once(&self, radio: &mut dyn SharedTransceiver) {
        // The broadcasts waiting first (on this link's channel), then its transaction.
        let broadcasts = lock(&self.shared).broadcasts.take();
        for packet in broadcasts.iter().flatten() {
            if radio.broadcast(&self.tuning, packet).is_err() {
                lock(&self.shared).usb_errors += 1;
            }
        }
        if radio.tune(&self.tuning).is_err() {
            lock(&self.shared).usb_errors += 1;
            std::thread::sleep(Duration::from_secs_f64(USB_ERROR_BACKOFF_S));
            return;
        }
        let now = self.clock.now_s();
        let bytes = lock(&self.shared).driver.next_transmission(now);
        let Some(bytes) = bytes else {
            // Dead: open a new connection (crazyflie-link itself never does).
            match Driver::connect(now, self.timeout_s, self.safelink, radio) {
                Ok(d) => {
                    let mut s = lock(&self.shared);
                    s.earlier_ack_s = s.driver.session().last_ack_s().or(s.earlier_ack_s);
                    s.driver = d;
                    s.deaths += 1;
                }
                Err(_) => {
                    lock(&self.shared).usb_errors += 1;
                    std::thread::sleep(Duration::from_secs_f64(USB_ERROR_BACKOFF_S));
                }
            }
            return;
        };
        let ack = match radio.transact(&bytes) {
            Ok(ack) => ack,
            Err(_) => {
                lock(&self.shared).usb_errors += 1;
                std::thread::sleep(Duration::from_secs_f64(USB_ERROR_BACKOFF_S));
                None
            }
        };
        let mut s = lock(&self.shared);
        if let Some(packet) = s.driver.complete(self.clock.now_s(), ack) {
            if let Some(lib) = &s.lib_tx {
                // Nobody listening any more only means crazyflie-lib is gone.
                let _ = lib.send(packet.clone());
            } else if s.early_console.len() < EARLY_CONSOLE_PACKETS
                && CrtpPacket::from_bytes(&packet).is_ok_and(|p| p.port() == PORT_CONSOLE)
            {
                s.early_console.push(packet.clone());
            }
            let _ = self.downlink.send(packet);
        }
    }
}

/// Connects the link `join` asks for on `radio` and answers `reply`; the slot when the
/// link is up and its owner still waits.
fn admit(
    radio: &mut dyn SharedTransceiver,
    join: Join,
    reply: &std_mpsc::Sender<Result<Joined, LinkError>>,
) -> Option<Slot> {
    let connected = radio
        .tune(&join.tuning)
        .and_then(|()| Driver::connect(join.clock.now_s(), join.timeout_s, join.safelink, radio));
    let driver = match connected {
        Ok(d) => d,
        Err(e) => {
            let _ = reply.send(Err(e));
            return None;
        }
    };
    let shared = Arc::new(Mutex::new(Shared::new(driver)));
    let (down_tx, down_rx) = mpsc::unbounded_channel();
    let (stop, gone) = (
        Arc::new(AtomicBool::new(false)),
        Arc::new(AtomicBool::new(false)),
    );
    let joined = Joined {
        shared: shared.clone(),
        downlink: down_rx,
        stop: stop.clone(),
        gone: gone.clone(),
    };
    reply.send(Ok(joined)).ok()?;
    Some(Slot {
        tuning: join.tuning,
        timeout_s: join.timeout_s,
        safelink: join.safelink,
        shared,
        downlink: down_tx,
        clock: join.clock,
        stop,
        gone,
    })
}

/// The dongle's thread: rounds of one transaction per link, links joining between
/// rounds, until the last has left.
fn run_hub(
    key: &HubKey,
    mut radio: Box<dyn SharedTransceiver>,
    joins: &std_mpsc::Receiver<(Join, std_mpsc::Sender<Result<Joined, LinkError>>)>,
) {
    let mut slots: Vec<Slot> = Vec::new();
    loop {
        while let Ok((join, reply)) = joins.try_recv() {
            slots.extend(admit(radio.as_mut(), join, &reply));
        }
        slots.retain(|s| {
            let leaving = s.stop.load(Ordering::Relaxed);
            if leaving {
                s.gone.store(true, Ordering::Relaxed);
            }
            !leaving
        });
        if slots.is_empty() {
            // Under the registry's lock no join can slip in between the look and the
            // removal: a link that finds the entry has sent its join already.
            let mut hubs = lock_hubs();
            match joins.try_recv() {
                Ok((join, reply)) => {
                    drop(hubs);
                    slots.extend(admit(radio.as_mut(), join, &reply));
                    continue;
                }
                Err(_) => {
                    hubs.remove(key);
                    return;
                }
            }
        }
        for slot in &slots {
            slot.transact_once(radio.as_mut());
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // tests may unwrap
mod tests {
    use super::*;
    use crate::link::air::{decode_air, encode_reply, AirRequest};
    use std::net::UdpSocket;

    /// A drone's air that acks every transaction with an empty payload and counts them.
    fn acking_air() -> (SocketAddr, Arc<AtomicU64>, Arc<AtomicBool>) {
        let (addr, count, done, _) = listening_air();
        (addr, count, done)
    }

    /// [`acking_air`], also keeping the broadcasts it hears.
    #[allow(clippy::type_complexity)] // a test fixture's handles
    fn listening_air() -> (
        SocketAddr,
        Arc<AtomicU64>,
        Arc<AtomicBool>,
        Arc<Mutex<Vec<Vec<u8>>>>,
    ) {
        let socket = UdpSocket::bind("127.0.0.1:0").unwrap();
        socket
            .set_read_timeout(Some(Duration::from_millis(20)))
            .unwrap();
        let addr = socket.local_addr().unwrap();
        let (count, done) = (
            Arc::new(AtomicU64::new(0)),
            Arc::new(AtomicBool::new(false)),
        );
        let heard = Arc::new(Mutex::new(Vec::new()));
        let (c, d, h) = (count.clone(), done.clone(), heard.clone());
        std::thread::spawn(move || {
            let mut buf = [0u8; 64];
            while !d.load(Ordering::Relaxed) {
                if let Ok((n, from)) = socket.recv_from(&mut buf) {
                    match decode_air(&buf[..n]).unwrap() {
                        AirRequest::Transaction { seq, .. } => {
                            c.fetch_add(1, Ordering::Relaxed);
                            let _ = socket.send_to(&encode_reply(seq, Some(&[])).unwrap(), from);
                        }
                        AirRequest::Broadcast(packet) => h.lock().unwrap().push(packet.to_vec()),
                    }
                }
            }
        });
        (addr, count, done, heard)
    }

    fn join_air(key: &HubKey, air: SocketAddr) -> Joined {
        let reply = Duration::from_millis(20);
        join(
            key.clone(),
            move || Ok(Box::new(AirSet::new(reply)) as Box<dyn SharedTransceiver>),
            Join {
                tuning: Tuning::Air(air),
                timeout_s: 1.0,
                safelink: false,
                clock: Clock(Instant::now()),
            },
        )
        .unwrap()
    }

    fn wait_until(what: &str, done: impl Fn() -> bool) {
        let deadline = Instant::now() + Duration::from_secs(5);
        while !done() {
            assert!(Instant::now() < deadline, "{what}");
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    #[test]
    fn links_on_one_dongle_take_turns_and_the_last_to_leave_stops_its_thread() {
        let key = HubKey::Air(9001);
        let (a, a_count, a_done) = acking_air();
        let (b, b_count, b_done) = acking_air();
        let first = join_air(&key, a);
        let second = join_air(&key, b);
        assert!(lock_hubs().contains_key(&key), "one thread for both");
        let start = Instant::now();
        let (a0, b0) = (
            a_count.load(Ordering::Relaxed),
            b_count.load(Ordering::Relaxed),
        );
        wait_until("both links on the air", || {
            a_count.load(Ordering::Relaxed) >= a0 + 30 && b_count.load(Ordering::Relaxed) >= b0 + 30
        });
        let elapsed_ms = start.elapsed().as_secs_f64() * 1e3;
        let (na, nb) = (
            a_count.load(Ordering::Relaxed) - a0,
            b_count.load(Ordering::Relaxed) - b0,
        );
        // Each link polls on its own; the dongle's schedule is shared: at most one
        // transaction a millisecond in all (a request counted before the wait began may
        // land inside it), and neither link starved.
        assert!(
            (na + nb) as f64 <= elapsed_ms + 3.0,
            "{} transactions in {elapsed_ms:.0} ms",
            na + nb
        );
        assert!(
            na.abs_diff(nb) <= na.max(nb) / 2 + 5,
            "turns: {na} and {nb}"
        );

        first.stop.store(true, Ordering::Relaxed);
        wait_until("the first link leaves", || {
            first.gone.load(Ordering::Relaxed)
        });
        let left_at = a_count.load(Ordering::Relaxed);
        std::thread::sleep(Duration::from_millis(50));
        assert!(
            a_count.load(Ordering::Relaxed) <= left_at + 1,
            "nothing for a link that left"
        );
        assert!(lock_hubs().contains_key(&key), "the other keeps the thread");
        second.stop.store(true, Ordering::Relaxed);
        wait_until("the thread stops with its last link", || {
            !lock_hubs().contains_key(&key)
        });
        // A new link starts a new thread.
        let again = join_air(&key, a);
        assert!(lock_hubs().contains_key(&key));
        again.stop.store(true, Ordering::Relaxed);
        wait_until("and stops it", || !lock_hubs().contains_key(&key));
        a_done.store(true, Ordering::Relaxed);
        b_done.store(true, Ordering::Relaxed);
    }

    #[test]
    fn a_broadcast_one_link_posts_reaches_every_drone_on_its_dongle_once() {
        let key = HubKey::Air(9002);
        let (a, _, a_done, a_heard) = listening_air();
        let (b, _, b_done, b_heard) = listening_air();
        let first = join_air(&key, a);
        let second = join_air(&key, b);
        let batch = vec![vec![0x61, 9, 1], vec![0x61, 9, 2]];
        lock(&first.shared).broadcasts = Some(batch.clone());
        wait_until("both drones hear the batch", || {
            a_heard.lock().unwrap().len() >= 2 && b_heard.lock().unwrap().len() >= 2
        });
        std::thread::sleep(Duration::from_millis(30));
        assert_eq!(*a_heard.lock().unwrap(), batch, "once, in order");
        assert_eq!(*b_heard.lock().unwrap(), batch, "the other drone too");
        // A batch not yet sent is replaced, not queued: only the newest goes out.
        {
            let mut s = lock(&second.shared);
            s.broadcasts = Some(vec![vec![0x61, 9, 3]]);
            s.broadcasts = Some(vec![vec![0x61, 9, 4]]);
        }
        wait_until("the newest batch heard", || {
            a_heard.lock().unwrap().len() >= 3
        });
        std::thread::sleep(Duration::from_millis(30));
        assert_eq!(a_heard.lock().unwrap()[2..], [vec![0x61, 9, 4]]);
        for j in [&first, &second] {
            j.stop.store(true, Ordering::Relaxed);
        }
        wait_until("the thread stops", || !lock_hubs().contains_key(&key));
        a_done.store(true, Ordering::Relaxed);
        b_done.store(true, Ordering::Relaxed);
    }
}
