//! The Vicon Tracker UDP object stream as bytes: one encoder (used by the SITL server to
//! stand in for Tracker) and one parser (used by the mocap source at flight time).
//!
//! It takes in datagrams and hands on [`ViconDatagram`]s of named objects with position
//! (mm, as on the wire) and Euler rotation (rad). Layout, little-endian, as Vicon
//! Tracker's "UDP Object Stream" documents it (facts.md): `u32 frame_number, u8
//! item_count`, then per item `u8 item_id (0 = object), u16 item_size (72 for an object),
//! char name[24] NUL-padded, f64 tx, ty, tz (mm), f64 rx, ry, rz (rad)`. Parsing never
//! panics: truncated data, a wrong object size, a name that is not UTF-8 and non-finite
//! numbers are [`ViconError`]s; items with an unknown id are skipped by their size field.
//! Bytes after the announced items are tolerated and counted
//! ([`ViconDatagram::trailing_bytes`]): a sender that pads its datagrams to a fixed size
//! must not make every frame unreadable.

use nalgebra::{Rotation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Tracker's default UDP object-stream port.
pub const DEFAULT_VICON_PORT: u16 = 51001;
/// Item id of an object item.
pub const ITEM_ID_OBJECT: u8 = 0;
/// Size field of an object item: 24 name bytes + 6 × f64.
pub const OBJECT_ITEM_SIZE: u16 = 72;
/// Bytes of the NUL-padded object name.
pub const NAME_LEN: usize = 24;
/// Bytes of the datagram header (frame number + item count).
const HEADER_LEN: usize = 5;
/// Bytes of an item header (id + size).
const ITEM_HEADER_LEN: usize = 3;

/// What can be wrong with a Vicon datagram.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum ViconError {
    /// The datagram ends before the header or an item is complete.
    #[error("datagram truncated: needed {needed} bytes at offset {offset}, {len} in all")]
    Truncated {
        /// Offset where reading stopped.
        offset: usize,
        /// Bytes needed from there.
        needed: usize,
        /// Datagram length.
        len: usize,
    },
    /// An object item whose size field is not 72.
    #[error("object item {index} has size {size}, expected 72")]
    BadObjectSize {
        /// Item index within the datagram.
        index: usize,
        /// Size field read.
        size: u16,
    },
    /// An object name that is not UTF-8.
    #[error("object item {index}: name is not UTF-8")]
    BadName {
        /// Item index.
        index: usize,
    },
    /// A NaN or infinite coordinate.
    #[error("object {name:?}: non-finite pose value")]
    NonFinite {
        /// Object name.
        name: String,
    },
    /// A name too long for the 24-byte field when encoding (23 bytes + NUL at most).
    #[error("object name {0:?} longer than 23 bytes")]
    NameTooLong(String),
}

/// One tracked object as the stream carries it.
#[derive(Debug, Clone, PartialEq)]
pub struct ViconObject {
    /// Object (subject) name, at most 23 bytes.
    pub name: String,
    /// Translation in the Vicon world frame, mm.
    pub translation_mm: [f64; 3],
    /// Euler rotation (rx, ry, rz), rad, as Tracker streams it.
    pub rotation_rad: [f64; 3],
}

/// One parsed datagram.
#[derive(Debug, Clone, PartialEq)]
pub struct ViconDatagram {
    /// Tracker's frame counter.
    pub frame_number: u32,
    /// The object items, in order.
    pub objects: Vec<ViconObject>,
    /// Bytes after the last announced item (padding), ignored.
    pub trailing_bytes: usize,
}

impl ViconDatagram {
    /// The object with this name, if present.
    pub fn object(&self, name: &str) -> Option<&ViconObject> {
        self.objects.iter().find(|o| o.name == name)
    }
}

/// How a streamed Euler triple `(rx, ry, rz)` composes to the rotation `world_from_body`
/// (`[mocap] euler` in `config/control.toml`).
///
/// Tracker's UDP object stream says only "Euler angles". Vicon's DataStream SDK, which
/// reads the same subject poses, composes its `GetSegmentGlobalRotationEulerXYZ` as
/// `R = Rx(rx) · Ry(ry) · Rz(rz)` (rotate about x, then the new y, then the new z; the
/// SDK's source, v1.8.0), so that is the default. Third-party stream receivers differ, so
/// check it on the real system before the first flight (rotate the object 90° about each
/// axis and compare the logged attitude): docs/hardware.md, "First real flight", says how.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EulerConvention {
    /// Intrinsic x-y-z: `R = Rx(rx) · Ry(ry) · Rz(rz)` (Vicon's DataStream SDK).
    #[default]
    IntrinsicXyz,
    /// Extrinsic (fixed-axis) x-y-z: `R = Rz(rz) · Ry(ry) · Rx(rx)`, roll-pitch-yaw.
    ExtrinsicXyz,
}

impl EulerConvention {
    /// The rotation `world_from_body` that `(rx, ry, rz)` stands for.
    pub fn rotation(self, rotation_rad: [f64; 3]) -> UnitQuaternion<f64> {
        let [rx, ry, rz] = rotation_rad;
        match self {
            Self::IntrinsicXyz => {
                UnitQuaternion::from_axis_angle(&Vector3::x_axis(), rx)
                    * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), ry)
                    * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), rz)
            }
            Self::ExtrinsicXyz => UnitQuaternion::from_euler_angles(rx, ry, rz),
        }
    }

    /// The Euler triple of this convention for a rotation (`ry` in ±π/2).
    pub fn euler(self, world_from_body: &UnitQuaternion<f64>) -> [f64; 3] {
        match self {
            Self::IntrinsicXyz => {
                // R = Rx Ry Rz has R02 = sin ry, R12 = −sin rx cos ry, R22 = cos rx cos ry,
                // R01 = −cos ry sin rz, R00 = cos ry cos rz.
                let r: Rotation3<f64> = world_from_body.to_rotation_matrix();
                let m = r.matrix();
                let ry = m[(0, 2)].clamp(-1.0, 1.0).asin();
                let rx = (-m[(1, 2)]).atan2(m[(2, 2)]);
                let rz = (-m[(0, 1)]).atan2(m[(0, 0)]);
                [rx, ry, rz]
            }
            Self::ExtrinsicXyz => {
                let (rx, ry, rz) = world_from_body.euler_angles();
                [rx, ry, rz]
            }
        }
    }
}

/// The rotation `world_from_body` of a streamed Euler triple in the default (Vicon
/// DataStream SDK) convention, [`EulerConvention::IntrinsicXyz`].
pub fn rotation_from_vicon_euler(rotation_rad: [f64; 3]) -> UnitQuaternion<f64> {
    EulerConvention::default().rotation(rotation_rad)
}

/// The Euler triple of the default convention for a rotation: what the SITL streams,
/// standing in for Tracker.
pub fn vicon_euler_from_rotation(world_from_body: &UnitQuaternion<f64>) -> [f64; 3] {
    EulerConvention::default().euler(world_from_body)
}

/// Encodes one datagram. Names longer than 23 bytes are truncated at a character
/// boundary (the field keeps a terminating NUL); at most 255 objects are written.
pub fn encode_datagram(frame: u32, objects: &[ViconObject]) -> Vec<u8> {
    let n = objects.len().min(usize::from(u8::MAX));
    let mut out = Vec::with_capacity(HEADER_LEN + n * (ITEM_HEADER_LEN + 72));
    out.extend_from_slice(&frame.to_le_bytes());
    out.push(n as u8);
    for o in &objects[..n] {
        out.push(ITEM_ID_OBJECT);
        out.extend_from_slice(&OBJECT_ITEM_SIZE.to_le_bytes());
        let mut name = [0u8; NAME_LEN];
        let mut end = o.name.len().min(NAME_LEN - 1);
        while !o.name.is_char_boundary(end) {
            end -= 1;
        }
        name[..end].copy_from_slice(&o.name.as_bytes()[..end]);
        out.extend_from_slice(&name);
        for v in o.translation_mm.iter().chain(o.rotation_rad.iter()) {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

/// Like [`encode_datagram`] but refuses names that do not fit instead of truncating.
pub fn try_encode_datagram(frame: u32, objects: &[ViconObject]) -> Result<Vec<u8>, ViconError> {
    if let Some(o) = objects.iter().find(|o| o.name.len() >= NAME_LEN) {
        return Err(ViconError::NameTooLong(o.name.clone()));
    }
    Ok(encode_datagram(frame, objects))
}

/// Parses one datagram (see the module docs for what is an error).
pub fn parse_datagram(bytes: &[u8]) -> Result<ViconDatagram, ViconError> {
    let mut at = 0usize;
    let header = take(bytes, &mut at, HEADER_LEN)?;
    let frame_number = u32::from_le_bytes([header[0], header[1], header[2], header[3]]);
    let count = usize::from(header[4]);
    let mut objects = Vec::with_capacity(count);
    for index in 0..count {
        let item = take(bytes, &mut at, ITEM_HEADER_LEN)?;
        let id = item[0];
        let size = u16::from_le_bytes([item[1], item[2]]);
        let body = take(bytes, &mut at, usize::from(size))?;
        if id != ITEM_ID_OBJECT {
            continue;
        }
        if size != OBJECT_ITEM_SIZE {
            return Err(ViconError::BadObjectSize { index, size });
        }
        objects.push(parse_object(index, body)?);
    }
    Ok(ViconDatagram {
        frame_number,
        objects,
        trailing_bytes: bytes.len() - at,
    })
}

fn parse_object(index: usize, body: &[u8]) -> Result<ViconObject, ViconError> {
    let (name_bytes, numbers) = body.split_at(NAME_LEN.min(body.len()));
    let end = name_bytes
        .iter()
        .position(|&b| b == 0)
        .unwrap_or(name_bytes.len());
    let name = std::str::from_utf8(&name_bytes[..end])
        .map_err(|_| ViconError::BadName { index })?
        .to_owned();
    let mut values = [0f64; 6];
    for (v, chunk) in values.iter_mut().zip(numbers.chunks_exact(8)) {
        let mut b = [0u8; 8];
        b.copy_from_slice(chunk);
        *v = f64::from_le_bytes(b);
    }
    if !values.iter().all(|v| v.is_finite()) {
        return Err(ViconError::NonFinite { name });
    }
    Ok(ViconObject {
        name,
        translation_mm: [values[0], values[1], values[2]],
        rotation_rad: [values[3], values[4], values[5]],
    })
}

fn take<'a>(bytes: &'a [u8], at: &mut usize, n: usize) -> Result<&'a [u8], ViconError> {
    let out = bytes.get(*at..*at + n).ok_or(ViconError::Truncated {
        offset: *at,
        needed: n,
        len: bytes.len(),
    })?;
    *at += n;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn object(name: &str) -> ViconObject {
        ViconObject {
            name: name.to_owned(),
            translation_mm: [1000.5, -250.0, 1234.0],
            rotation_rad: [0.1, -0.2, 3.0],
        }
    }

    #[test]
    fn round_trips_two_objects() {
        let objs = vec![object("cf1"), object("wand")];
        let bytes = encode_datagram(42, &objs);
        assert_eq!(bytes.len(), 5 + 2 * 75);
        let d = parse_datagram(&bytes).expect("parses");
        assert_eq!(d.frame_number, 42);
        assert_eq!(d.objects, objs);
    }

    #[test]
    fn lays_out_fields_little_endian_at_documented_offsets() {
        let bytes = encode_datagram(0x0102_0304, &[object("cf")]);
        assert_eq!(&bytes[..5], &[4, 3, 2, 1, 1]);
        assert_eq!(&bytes[5..8], &[0, 72, 0]);
        assert_eq!(&bytes[8..10], b"cf");
        assert!(bytes[10..32].iter().all(|&b| b == 0));
        assert_eq!(&bytes[32..40], &1000.5f64.to_le_bytes());
        assert_eq!(&bytes[72..80], &3.0f64.to_le_bytes());
    }

    #[test]
    fn skips_unknown_items_by_their_size() {
        let mut bytes = encode_datagram(7, &[object("cf")]);
        bytes[4] = 2;
        bytes.extend_from_slice(&[9, 4, 0, 1, 2, 3, 4]);
        let d = parse_datagram(&bytes).expect("parses");
        assert_eq!(d.objects.len(), 1);
    }

    #[test]
    fn rejects_truncated_wrong_size_bad_name_and_nan() {
        let good = encode_datagram(1, &[object("cf")]);
        assert!(matches!(
            parse_datagram(&good[..good.len() - 1]),
            Err(ViconError::Truncated { .. })
        ));
        let mut wrong = good.clone();
        wrong[6] = 71;
        wrong.pop();
        assert!(matches!(
            parse_datagram(&wrong),
            Err(ViconError::BadObjectSize { size: 71, .. })
        ));
        let mut bad_name = good.clone();
        bad_name[8] = 0xFF;
        assert!(matches!(
            parse_datagram(&bad_name),
            Err(ViconError::BadName { .. })
        ));
        let mut nan = object("cf");
        nan.translation_mm[1] = f64::NAN;
        assert!(matches!(
            parse_datagram(&encode_datagram(1, &[nan])),
            Err(ViconError::NonFinite { .. })
        ));
    }

    #[test]
    fn tolerates_and_counts_padding_after_the_items() {
        let good = encode_datagram(9, &[object("cf")]);
        let mut padded = good.clone();
        padded.resize(1024, 0);
        let d = parse_datagram(&padded).expect("padding is tolerated");
        assert_eq!(d.objects, parse_datagram(&good).expect("parses").objects);
        assert_eq!(d.trailing_bytes, 1024 - good.len());
        assert_eq!(parse_datagram(&good).expect("parses").trailing_bytes, 0);
    }

    #[test]
    fn refuses_or_truncates_long_names() {
        let long = object("a_name_that_is_far_too_long_for_vicon");
        assert!(try_encode_datagram(0, std::slice::from_ref(&long)).is_err());
        let d = parse_datagram(&encode_datagram(0, &[long])).expect("parses");
        assert_eq!(d.objects[0].name.len(), 23);
    }

    #[test]
    fn euler_helpers_invert_each_other_in_both_conventions() {
        let q = UnitQuaternion::from_euler_angles(0.3, -0.2, 2.5);
        for conv in [EulerConvention::IntrinsicXyz, EulerConvention::ExtrinsicXyz] {
            let back = conv.rotation(conv.euler(&q));
            assert!(q.angle_to(&back) < 1e-12, "{conv:?}");
        }
        let back = rotation_from_vicon_euler(vicon_euler_from_rotation(&q));
        assert!(q.angle_to(&back) < 1e-12);
    }

    #[test]
    fn each_convention_composes_its_elementary_rotations_in_its_order() {
        use std::f64::consts::FRAC_PI_2;
        let about = |axis, angle| Rotation3::from_axis_angle(&axis, angle);
        let (x, y, z) = (Vector3::x_axis(), Vector3::y_axis(), Vector3::z_axis());
        let e = [0.4, -0.3, 1.1];
        // (convention, R for `e`, where rx = rz = 90° carries the body's x axis):
        // intrinsic: rx tips the body's y up to world z, then rz turns about that tipped
        // z axis, carrying body x to world z; extrinsic: rx about world x leaves body x
        // alone, then rz about world z turns it to world y.
        let cases = [
            (
                EulerConvention::IntrinsicXyz,
                about(x, e[0]) * about(y, e[1]) * about(z, e[2]),
                Vector3::new(0.0, 0.0, 1.0),
            ),
            (
                EulerConvention::ExtrinsicXyz,
                about(z, e[2]) * about(y, e[1]) * about(x, e[0]),
                Vector3::new(0.0, 1.0, 0.0),
            ),
        ];
        for (conv, expected, body_x) in cases {
            let got = conv.rotation(e).to_rotation_matrix();
            assert!(
                (got.matrix() - expected.matrix()).norm() < 1e-12,
                "{conv:?}"
            );
            let turned = conv.rotation([FRAC_PI_2, 0.0, FRAC_PI_2]) * Vector3::x();
            assert!((turned - body_x).norm() < 1e-12, "{conv:?}: {turned}");
        }
    }

    #[test]
    fn the_two_conventions_agree_on_a_pure_yaw_and_differ_otherwise() {
        let yaw = [0.0, 0.0, 0.7];
        let a = EulerConvention::IntrinsicXyz.rotation(yaw);
        let b = EulerConvention::ExtrinsicXyz.rotation(yaw);
        assert!(a.angle_to(&b) < 1e-12);
        let tilted = [0.3, 0.2, 0.7];
        let a = EulerConvention::IntrinsicXyz.rotation(tilted);
        let b = EulerConvention::ExtrinsicXyz.rotation(tilted);
        assert!(a.angle_to(&b) > 0.05);
    }

    proptest! {
        #[test]
        fn parse_never_panics_on_random_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
            let _ = parse_datagram(&bytes);
        }

        #[test]
        fn parse_never_panics_on_mutated_datagrams(
            flips in proptest::collection::vec((0usize..155, any::<u8>()), 1..8),
            cut in 0usize..156,
        ) {
            let mut bytes = encode_datagram(3, &[object("cf"), object("x")]);
            for (i, v) in flips {
                bytes[i] = v;
            }
            bytes.truncate(cut);
            let _ = parse_datagram(&bytes);
        }

        #[test]
        fn round_trips_random_finite_objects(
            frame in any::<u32>(),
            t in proptest::array::uniform3(-1e5f64..1e5),
            r in proptest::array::uniform3(-4f64..4.0),
            name in "[a-zA-Z0-9_]{0,23}",
        ) {
            let o = ViconObject { name, translation_mm: t, rotation_rad: r };
            let d = parse_datagram(&encode_datagram(frame, std::slice::from_ref(&o))).expect("parses");
            prop_assert_eq!(d.frame_number, frame);
            prop_assert_eq!(&d.objects[0], &o);
        }
    }
}
