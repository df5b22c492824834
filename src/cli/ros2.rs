//! `fly --ros2 [ENDPOINT]`: the flight's drones as ROS 2 topics over rmw_zenoh
//! ([`crate::bus::ros2_mirror`], the `zenoh` feature). Without the feature the option is
//! refused with one line, and the types below are empty, so the flight code reads the
//! same in both builds.

use super::fly_options::FlyOptions;
use super::CliError;
use crate::bus::ros2::{self, MirroredDrone};

#[cfg(feature = "zenoh")]
pub(super) use crate::bus::ros2_mirror::Ros2Mirror;

/// The ROS domain: `--ros2-domain`, else `$ROS_DOMAIN_ID` (as every ROS 2 node reads
/// it), else 0.
fn domain(opts: &FlyOptions) -> Result<u32, CliError> {
    if let Some(d) = opts.ros2_domain {
        return Ok(d);
    }
    match std::env::var("ROS_DOMAIN_ID") {
        Ok(text) if !text.trim().is_empty() => text.trim().parse().map_err(|_| {
            CliError::input(format!(
                "--ros2: ROS_DOMAIN_ID={text:?} is not a domain number (give --ros2-domain N)"
            ))
        }),
        _ => Ok(0),
    }
}

/// What `--ros2` asks for, checked before anything is started.
#[cfg_attr(not(feature = "zenoh"), allow(dead_code))] // only the endpoint is read there
pub(super) struct Ros2Plan {
    domain: u32,
    endpoint: String,
    prefix: String,
    node: String,
    drones: Vec<MirroredDrone>,
}

/// Checks `--ros2` and its names (the domain, the prefix, node `node`, every drone's
/// name as a ROS name) when it is given; without the `zenoh` feature, refuses it.
pub(super) fn plan(
    opts: &FlyOptions,
    node: &str,
    drones: Vec<MirroredDrone>,
) -> Result<Option<Ros2Plan>, CliError> {
    let Some(endpoint) = &opts.ros2 else {
        return Ok(None);
    };
    let domain = domain(opts)?;
    if !cfg!(feature = "zenoh") {
        return Err(CliError::input(
            "--ros2: this build has no ROS 2 bridge: build it with `cargo build --features zenoh`",
        ));
    }
    let bad = |what: &str, e: String| CliError::input(format!("--ros2: {what} {e}"));
    ros2::name_token(&opts.ros2_prefix).map_err(|e| bad("--ros2-prefix", e))?;
    ros2::name_token(node).map_err(|e| bad("node", e))?;
    for d in &drones {
        ros2::name_token(&d.name).map_err(|e| bad("drone", e))?;
    }
    Ok(Some(Ros2Plan {
        domain,
        endpoint: endpoint.clone(),
        prefix: opts.ros2_prefix.clone(),
        node: node.to_string(),
        drones,
    }))
}

/// Starts the mirror `plan` describes.
#[cfg(feature = "zenoh")]
pub(super) fn start(plan: Option<Ros2Plan>) -> Result<Option<Ros2Mirror>, CliError> {
    let Some(plan) = plan else {
        return Ok(None);
    };
    let options = crate::bus::ros2_mirror::Ros2Options {
        domain: plan.domain,
        prefix: plan.prefix,
        node: plan.node,
        zenoh: crate::bus::zenoh::ZenohConfig {
            connect: vec![plan.endpoint.clone()],
            ..Default::default()
        },
    };
    let mirror = Ros2Mirror::start(&options, &plan.drones).map_err(CliError::input)?;
    eprintln!(
        "ROS 2 (rmw_zenoh, domain {}, via {}): node {}, {} topics ({} …)",
        options.domain,
        plan.endpoint,
        options.node,
        mirror.topics.len(),
        mirror.topics.first().map_or("", String::as_str)
    );
    Ok(Some(mirror))
}

/// Without the `zenoh` feature, [`plan`] has refused every `--ros2`.
#[cfg(not(feature = "zenoh"))]
pub(super) fn start(plan: Option<Ros2Plan>) -> Result<Option<Ros2Mirror>, CliError> {
    match plan {
        Some(p) => Err(CliError::input(format!(
            "--ros2 {}: this build has no ROS 2 bridge",
            p.endpoint
        ))),
        None => Ok(None),
    }
}

/// No mirror runs in a build without the `zenoh` feature.
#[cfg(not(feature = "zenoh"))]
pub(super) enum Ros2Mirror {}

#[cfg(not(feature = "zenoh"))]
impl Ros2Mirror {
    pub(super) fn feed(&self) -> Ros2Feed {
        match *self {}
    }

    pub(super) fn forward_broadcast(
        &self,
        _rx: tokio::sync::broadcast::Receiver<crate::record::Record>,
    ) -> std::thread::JoinHandle<()> {
        match *self {}
    }

    pub(super) fn finish(self) -> &'static str {
        match self {}
    }
}

/// No feed exists in a build without the `zenoh` feature.
#[cfg(not(feature = "zenoh"))]
#[derive(Clone)]
pub(super) enum Ros2Feed {}

#[cfg(not(feature = "zenoh"))]
impl Ros2Feed {
    pub(super) fn push(&self, _drone: usize, _record: &crate::record::Record) {
        match *self {}
    }
}

/// What drones the mirror names: each one's name and goal at the flight height.
pub(super) fn drone(name: &str, goal: crate::scene::Goal, height_m: f64) -> MirroredDrone {
    MirroredDrone {
        name: name.to_string(),
        goal_m: [goal.position[0], goal.position[1], height_m],
    }
}
