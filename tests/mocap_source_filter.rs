//! `fly --mocap-source`: the Vicon listener, bound to its configured address, hands on
//! only the datagrams of the configured sender and counts every other sender's as
//! dropped. Two real senders over loopback: one the filter names, one an intruder
//! streaming the same object at another place (which, if it got through, would move the
//! drone's estimate).

use std::net::{SocketAddr, UdpSocket};
use std::time::{Duration, Instant};

use groundstation::mocap::vicon::{encode_datagram, ViconObject};
use groundstation::mocap::{parse_sender, MocapPose, ViconReceiver, ViconSource};

const FRAMES: u32 = 20;

fn datagram(frame: u32, x_mm: f64) -> Vec<u8> {
    encode_datagram(
        frame,
        &[ViconObject {
            name: "cf1".into(),
            translation_mm: [x_mm, 0.0, 500.0],
            rotation_rad: [0.0; 3],
        }],
    )
}

/// Binds a receiver on loopback with `filter`, lets `trusted` (x = 1 m) and `intruder`
/// (x = −1 m) each send [`FRAMES`] datagrams, and returns what came through.
fn listen(filter: &str, trusted: &UdpSocket, intruder: &UdpSocket) -> (Vec<MocapPose>, u64, u64) {
    let bind: SocketAddr = "127.0.0.1:0".parse().expect("address");
    let source =
        ViconSource::with_sender_filter("cf1", Some(parse_sender(filter).expect("filter")));
    let mut rx = ViconReceiver::bind(bind, source).expect("binds");
    let to = rx.local_addr().expect("bound address");
    assert_eq!(to.ip(), bind.ip(), "binds only the configured address");
    for frame in 1..=FRAMES {
        // The intruder's frame numbers run ahead, as a replayed stream's would.
        intruder
            .send_to(&datagram(frame + 1000, -1000.0), to)
            .expect("intruder sends");
        trusted
            .send_to(&datagram(frame, 1000.0), to)
            .expect("trusted sends");
    }
    let mut poses = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(5);
    while rx.stats().datagrams < u64::from(2 * FRAMES) && Instant::now() < deadline {
        poses.extend(rx.poll(0.0));
        std::thread::sleep(Duration::from_millis(5));
    }
    poses.extend(rx.poll(0.0));
    let stats = rx.stats();
    (poses, stats.datagrams, stats.foreign_sender)
}

#[test]
fn drops_datagrams_from_a_second_sender_on_another_port() {
    let trusted = UdpSocket::bind("127.0.0.1:0").expect("trusted socket");
    let intruder = UdpSocket::bind("127.0.0.1:0").expect("intruder socket");
    let filter = trusted.local_addr().expect("address").to_string();
    let (poses, datagrams, dropped) = listen(&filter, &trusted, &intruder);
    assert_eq!(datagrams, u64::from(2 * FRAMES));
    assert_eq!(
        dropped,
        u64::from(FRAMES),
        "every intruder datagram dropped"
    );
    assert_eq!(
        poses.len(),
        FRAMES as usize,
        "every trusted frame handed on"
    );
    assert!(poses.iter().all(|p| (p.position_m[0] - 1.0).abs() < 1e-9));
}

#[test]
fn drops_datagrams_from_another_address_whatever_its_port() {
    // Linux routes all of 127.0.0.0/8 to loopback, so 127.0.0.2 is a second host.
    let trusted = UdpSocket::bind("127.0.0.2:0").expect("trusted socket");
    let intruder = UdpSocket::bind("127.0.0.1:0").expect("intruder socket");
    let (poses, _, dropped) = listen("127.0.0.2", &trusted, &intruder);
    assert_eq!(dropped, u64::from(FRAMES));
    assert_eq!(poses.len(), FRAMES as usize);
    assert!(poses.iter().all(|p| p.position_m[0] > 0.0));
}

#[test]
fn parses_sender_filters_and_refuses_garbage() {
    let with_port = parse_sender("10.0.0.2:51001").expect("ip:port");
    assert_eq!(with_port.port, Some(51001));
    let any_port = parse_sender("10.0.0.2").expect("ip");
    assert_eq!(any_port.port, None);
    assert!(any_port.admits("10.0.0.2:9".parse().expect("addr")));
    assert!(!with_port.admits("10.0.0.2:9".parse().expect("addr")));
    assert!(parse_sender("vicon-host").is_err());
    assert!(parse_sender("10.0.0.2:99999").is_err());
}
