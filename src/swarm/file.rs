//! The swarm file: one `[[drone]]` table per drone (name, link, mocap object, start,
//! goal, optional flight settings) and an optional `[separation]` table, TOML, read
//! with serde (`deny_unknown_fields`) and checked against its scene ([`Swarm::validate`]);
//! every failure is one line naming the file, the key and the reason (docs/swarm.md).

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::separation::SeparationConfig;
use super::SwarmError;
use crate::scene::{Goal, Point2, Scene, SceneError};

/// One drone of a swarm (`[[drone]]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DroneSpec {
    /// Unique name, `[A-Za-z0-9_-]+`, at most 23 bytes (a Vicon object name). Required.
    pub name: String,
    /// Link: `sitl`, `udp://HOST:PORT` or `radio://…` (as `fly --uri`). Required.
    pub uri: String,
    /// Name of its object in the mocap stream. Default: `name`.
    #[serde(default)]
    pub mocap_object: Option<String>,
    /// Start on the floor, m. Required.
    pub start: Point2,
    /// Goal centre, m. Required.
    pub goal: Point2,
    /// Goal radius, m. Default: the scene's `goal.radius`.
    #[serde(default)]
    pub goal_radius: Option<f64>,
    /// Flight height, m. Default: the scene's `flight.height`.
    #[serde(default)]
    pub height: Option<f64>,
    /// Speed limit, m/s. Default: the scene's `flight.max_speed`.
    #[serde(default)]
    pub max_speed: Option<f64>,
    /// The id it takes its pose by from packed broadcasts: its radio address's low byte
    /// (the firmware's `my_id = address & 0xFF`). Default: that byte of a `radio://`
    /// URI's address (which this key, if given, must equal), else its place in the file
    /// plus one.
    #[serde(default)]
    pub radio_id: Option<u8>,
    /// The ground station that flies it when the mission is shared over the mission bus
    /// (`fly --station NAME`: each station flies the drones that name it). Same form as
    /// `name`. Ignored when one process flies the whole file.
    #[serde(default)]
    pub station: Option<String>,
}

impl DroneSpec {
    /// The low byte of its `radio://` URI's address, if it has one.
    fn uri_radio_id(&self) -> Option<u8> {
        crate::link::RadioTarget::parse(&self.uri)
            .ok()
            .map(|t| t.address[4])
    }

    /// Its packed-pose id ([`DroneSpec::radio_id`]) as drone `index` of the file.
    pub fn packed_id(&self, index: usize) -> u8 {
        self.radio_id
            .or_else(|| self.uri_radio_id())
            .unwrap_or(((index + 1) & 0xFF) as u8)
    }

    /// The mocap object it is tracked by.
    pub fn mocap_object(&self) -> &str {
        self.mocap_object.as_deref().unwrap_or(&self.name)
    }

    /// Its goal region in `scene` (the scene's radius unless given).
    pub fn goal(&self, scene: &Scene) -> Goal {
        Goal {
            position: self.goal,
            radius_m: self.goal_radius.unwrap_or(scene.goal.radius_m),
        }
    }

    /// Its flight height in `scene`, m.
    pub fn height_m(&self, scene: &Scene) -> f64 {
        self.height.unwrap_or(scene.flight.height_m)
    }

    /// Its speed limit in `scene`, m/s.
    pub fn max_speed_m_s(&self, scene: &Scene) -> f64 {
        self.max_speed.unwrap_or(scene.flight.max_speed_m_s)
    }
}

/// How the ground station gets each drone its pose (`[radio] poses`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PoseDelivery {
    /// Each drone's own pose on its own link (localization type 8, acked and retried
    /// like a setpoint).
    #[default]
    Unicast,
    /// Every drone's pose in packed broadcasts, two drones a packet (localization type
    /// 9, `extPosePackedHandler`), each drone taking the item with its id: 8 packets a
    /// mocap frame for 16 drones instead of 16, but best effort: a broadcast has no ack,
    /// so one lost on the air is not sent again.
    PackedBroadcast,
}

/// The radio settings of a swarm (`[radio]`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RadioConfig {
    /// How poses reach the drones. Default [`PoseDelivery::Unicast`].
    pub poses: PoseDelivery,
    /// An operator's abort also goes out as one broadcast emergency stop (supervisor
    /// port, `CMD_EMERGENCY_STOP`), every tick while it lasts, beside each drone's own:
    /// it reaches a drone whose own link is lost. Default true.
    pub broadcast_estop: bool,
}

impl Default for RadioConfig {
    fn default() -> Self {
        Self {
            poses: PoseDelivery::Unicast,
            broadcast_estop: true,
        }
    }
}

/// A swarm file's contents.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Swarm {
    /// The drones, in file order. At least one.
    #[serde(rename = "drone", default)]
    pub drones: Vec<DroneSpec>,
    /// The separation layer. Default: [`SeparationConfig::default`].
    #[serde(default)]
    pub separation: SeparationConfig,
    /// Radio settings. Default: [`RadioConfig::default`].
    #[serde(default)]
    pub radio: RadioConfig,
    /// Where it came from (not a key).
    #[serde(skip)]
    pub source: String,
}

/// The table the text `before` an error ends in: `drone[i]` inside the i-th
/// `[[drone]]`, the header's name inside another table, `None` at the top.
fn table_at(before: &str) -> Option<String> {
    let mut drones = 0;
    let mut table = None;
    for line in before.lines().map(str::trim) {
        if line.starts_with("[[drone]]") {
            table = Some(format!("drone[{drones}]"));
            drones += 1;
        } else if line.starts_with('[') {
            table = Some(line.trim_matches(|c| c == '[' || c == ']').to_string());
        }
    }
    table
}

/// Whether `name` is one or more of `[A-Za-z0-9_-]`: the form of the file's names (a
/// drone, a mocap object, a station) and of the mission bus's key chunks.
pub fn is_plain_name(name: &str) -> bool {
    !name.is_empty()
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
}

/// Longest object name a Vicon frame carries, bytes (its name field less the NUL).
const MAX_NAME_BYTES: usize = crate::mocap::vicon::NAME_LEN - 1;

/// The swarm files shipped in `swarms/` (`--swarm NAME` finds them by these names).
pub const SHIPPED_SWARMS: [&str; 7] = [
    "case1-swarm4",
    "case1-swarm8",
    "case1-swarm8-stations",
    "case1-swarm16",
    "case2-swarm4",
    "case2-swarm8",
    "case2-swarm16",
];

/// The text of each of [`SHIPPED_SWARMS`], compiled into the binary so that a copy of it
/// away from its source tree still flies them by name.
pub fn shipped_swarm_text(name: &str) -> Option<&'static str> {
    Some(match name {
        "case1-swarm4" => include_str!("../../swarms/case1-swarm4.toml"),
        "case1-swarm8" => include_str!("../../swarms/case1-swarm8.toml"),
        "case1-swarm8-stations" => include_str!("../../swarms/case1-swarm8-stations.toml"),
        "case1-swarm16" => include_str!("../../swarms/case1-swarm16.toml"),
        "case2-swarm4" => include_str!("../../swarms/case2-swarm4.toml"),
        "case2-swarm8" => include_str!("../../swarms/case2-swarm8.toml"),
        "case2-swarm16" => include_str!("../../swarms/case2-swarm16.toml"),
        _ => return None,
    })
}

impl Swarm {
    /// The shipped swarm `name` ([`SHIPPED_SWARMS`]) checked against `scene`; `None` for
    /// any other name. Its source is `NAME (shipped)`.
    pub fn shipped(name: &str, scene: &Scene) -> Option<Result<Self, SwarmError>> {
        shipped_swarm_text(name)
            .map(|text| Self::from_toml_str(text, &crate::scene::shipped_source(name), scene))
    }

    /// Reads `path` and checks it against `scene`.
    pub fn load(path: &Path, scene: &Scene) -> Result<Self, SwarmError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| SwarmError::Io {
            file: file.clone(),
            reason: e.to_string(),
        })?;
        Self::from_toml_str(&text, &file, scene)
    }

    /// Parses swarm text (`source` names it in errors) and checks it against `scene`.
    pub fn from_toml_str(text: &str, source: &str, scene: &Scene) -> Result<Self, SwarmError> {
        let mut swarm: Swarm = toml::from_str(text).map_err(|e: toml::de::Error| {
            let (line, column) = crate::scene::toml_error_position(text, &e);
            let offset = e.span().map_or(0, |s| s.start);
            let before = &text[..offset.min(text.len())];
            let reason = e.message().replace('\n', " ");
            SwarmError::Syntax {
                file: source.to_string(),
                line,
                column,
                reason: match table_at(before) {
                    Some(table) => format!("{table}: {reason}"),
                    None => reason,
                },
            }
        })?;
        swarm.source = source.to_string();
        swarm.validate(scene)?;
        Ok(swarm)
    }

    fn invalid(&self, key: String, reason: impl Into<String>) -> SwarmError {
        SwarmError::Invalid {
            file: self.source.clone(),
            key,
            reason: reason.into(),
        }
    }

    /// Checks every rule against `scene`, naming the first bad key: names and mocap
    /// objects unique and well formed, links that parse, each start and goal placed as a
    /// scene's own (inside the arena, clear of the inflated obstacles, the goal reachable
    /// from the start), starts and goals kept apart by the separation distance, positive
    /// optional settings, the separation settings in range.
    pub fn validate(&self, scene: &Scene) -> Result<(), SwarmError> {
        if self.drones.is_empty() {
            return Err(self.invalid("drone".into(), "no [[drone]] table: a swarm needs one"));
        }
        self.separation.validate().map_err(|e| match e {
            SwarmError::Config(m) => match m.split_once(": ") {
                Some((key, reason)) => self.invalid(key.into(), reason),
                None => self.invalid("separation".into(), m),
            },
            other => other,
        })?;
        let d_min = self.separation.min_distance_m(scene.flight.robot_radius_m);
        for (i, d) in self.drones.iter().enumerate() {
            let key = |k: &str| format!("drone[{i}].{k}");
            self.check_names(i, d)?;
            d.uri
                .parse::<crate::link::LinkUri>()
                .map_err(|e| self.invalid(key("uri"), e.to_string()))?;
            self.check_radio_id(i, d)?;
            for (k, v) in [
                ("goal_radius", d.goal_radius),
                ("height", d.height),
                ("max_speed", d.max_speed),
            ] {
                if let Some(v) = v.filter(|v| !(v.is_finite() && *v > 0.0)) {
                    return Err(self.invalid(key(k), format!("must be > 0, got {v}")));
                }
            }
            let mut own = scene.clone();
            own.goal = d.goal(scene);
            own.flight.start = Some(d.start);
            own.validate()
                .map_err(|e| self.placement_error(i, d, &scene.name, e))?;
            for (j, other) in self.drones[..i].iter().enumerate() {
                for (k, p, q) in [
                    ("start", d.start, other.start),
                    ("goal", d.goal, other.goal),
                ] {
                    let gap = (p[0] - q[0]).hypot(p[1] - q[1]);
                    if gap < d_min {
                        return Err(self.invalid(
                            key(k),
                            format!(
                                "{gap:.3} m from drone[{j}] (\"{}\")'s, closer than 2 robot radii + separation.margin_m = {d_min} m",
                                other.name
                            ),
                        ));
                    }
                }
            }
        }
        Ok(())
    }

    /// Drone `i`'s packed-pose id: as its `radio://` address says, and, when poses go
    /// out packed, not an earlier drone's (it would fly on the other's pose).
    fn check_radio_id(&self, i: usize, d: &DroneSpec) -> Result<(), SwarmError> {
        let key = format!("drone[{i}].radio_id");
        if let (Some(given), Some(own)) = (d.radio_id, d.uri_radio_id()) {
            if given != own {
                return Err(self.invalid(
                    key,
                    format!(
                        "0x{given:02X}, but the firmware takes the low byte of its address in {}: 0x{own:02X}",
                        d.uri
                    ),
                ));
            }
        }
        if self.radio.poses == PoseDelivery::PackedBroadcast {
            let id = d.packed_id(i);
            if let Some(j) = (0..i).find(|&j| self.drones[j].packed_id(j) == id) {
                return Err(self.invalid(
                    key,
                    format!(
                        "0x{id:02X} is drone[{j}] (\"{}\")'s too, and packed poses tell drones apart by it: give each its own radio address",
                        self.drones[j].name
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Drone `i`'s name and mocap object: well formed and not used by an earlier drone.
    fn check_names(&self, i: usize, d: &DroneSpec) -> Result<(), SwarmError> {
        let key = |k: &str| format!("drone[{i}].{k}");
        for (k, name) in [
            ("name", d.name.as_str()),
            ("mocap_object", d.mocap_object()),
        ]
        .into_iter()
        .chain(d.station.as_deref().map(|s| ("station", s)))
        {
            let ok = is_plain_name(name) && name.len() <= MAX_NAME_BYTES;
            if !ok {
                return Err(self.invalid(
                    key(k),
                    format!("\"{name}\": must be 1 to {MAX_NAME_BYTES} of [A-Za-z0-9_-]"),
                ));
            }
        }
        for (j, other) in self.drones[..i].iter().enumerate() {
            if other.name == d.name {
                return Err(self.invalid(
                    key("name"),
                    format!("\"{}\" is drone[{j}]'s name too", d.name),
                ));
            }
            if other.mocap_object() == d.mocap_object() {
                return Err(self.invalid(
                    key("mocap_object"),
                    format!("\"{}\" is drone[{j}]'s mocap object too", d.mocap_object()),
                ));
            }
        }
        Ok(())
    }

    /// The ground stations its drones name, in order of first mention.
    pub fn stations(&self) -> Vec<&str> {
        let mut out: Vec<&str> = Vec::new();
        for s in self.drones.iter().filter_map(|d| d.station.as_deref()) {
            if !out.contains(&s) {
                out.push(s);
            }
        }
        out
    }

    /// The indices of the drones station `station` flies, checked: every drone names its
    /// station (`drone[i].station`), and `station` is one of them.
    pub fn drones_of_station(&self, station: &str) -> Result<Vec<usize>, SwarmError> {
        if let Some(i) = self.drones.iter().position(|d| d.station.is_none()) {
            return Err(self.invalid(
                format!("drone[{i}].station"),
                format!(
                    "missing: a mission shared between ground stations needs each drone's station (drone \"{}\")",
                    self.drones[i].name
                ),
            ));
        }
        let own: Vec<usize> = (0..self.drones.len())
            .filter(|&i| self.drones[i].station.as_deref() == Some(station))
            .collect();
        if own.is_empty() {
            return Err(self.invalid(
                "drone[*].station".into(),
                format!(
                    "no drone names station \"{station}\" (its stations: {})",
                    self.stations().join(", ")
                ),
            ));
        }
        Ok(own)
    }

    /// The same swarm with only the drones at `indices` (in file order), e.g. one
    /// station's: for planning and checking what this process flies.
    pub fn subset(&self, indices: &[usize]) -> Self {
        Self {
            drones: (0..self.drones.len())
                .filter(|i| indices.contains(i))
                .map(|i| self.drones[i].clone())
                .collect(),
            ..self.clone()
        }
    }

    /// A short fingerprint of the file's contents (every key, not its comments or
    /// layout): the stations of one mission check they fly the same swarm.
    pub fn fingerprint(&self) -> u64 {
        use sha2::Digest;
        let text = toml::to_string(self).unwrap_or_default();
        let digest = sha2::Sha256::digest(text.as_bytes());
        u64::from_le_bytes(digest[..8].try_into().unwrap_or([0; 8]))
    }

    /// A scene rule broken by drone `i`'s start or goal, said of the drone's key.
    fn placement_error(
        &self,
        i: usize,
        d: &DroneSpec,
        scene_name: &str,
        e: SceneError,
    ) -> SwarmError {
        let (key, reason) = match e {
            SceneError::Invalid { key, reason, .. } => {
                let own = match key.as_str() {
                    "flight.start" => "start",
                    "goal.position" => "goal",
                    "goal.radius" => "goal_radius",
                    "flight.height" => "height",
                    "flight.max_speed" => "max_speed",
                    other => other,
                };
                (format!("drone[{i}].{own}"), reason)
            }
            other => (format!("drone[{i}]"), other.to_string()),
        };
        self.invalid(
            key,
            format!("drone \"{}\" {reason} (scene {scene_name})", d.name),
        )
    }
}
