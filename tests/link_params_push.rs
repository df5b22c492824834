//! The parameter push against the SITL Crazyflie: through loss with and without the
//! Crazyradio's acks, the protocol-version gate before anything is written, and a name
//! missing from the drone's TOC (`link::params::push_params`).

use std::sync::{Arc, Mutex};

use groundstation::link::params::{
    parse_params, push_params, PushReport, PushTiming, DEFAULT_PARAMS_TOML,
};
use groundstation::link::LinkError;
use groundstation::sim::{RadioFaults, SimConfig, Sitl, SitlLink};

/// Pushes the parameters of `text` to a SITL made from `cfg`, the flight clock advancing
/// 1 ms per wait.
fn push_to(cfg: SimConfig, text: &str) -> Result<PushReport, LinkError> {
    push_over(cfg, text).map(|(report, _)| report)
}

/// [`push_to`], with the link it pushed over.
fn push_over(cfg: SimConfig, text: &str) -> Result<(PushReport, SitlLink), LinkError> {
    let sitl = Arc::new(Mutex::new(Sitl::new(cfg)));
    let mut link = SitlLink::new(sitl.clone());
    let mut t = 0.0;
    let mut wait = || {
        t += 0.001;
        if let Ok(mut s) = sitl.lock() {
            s.advance_to(t);
        }
        t
    };
    let settings = parse_params(text).expect("known names");
    let report = push_params(&mut link, &settings, &mut wait, PushTiming::default())?;
    assert_eq!(report.written.len(), settings.len());
    Ok((report, link))
}

/// Pushes the shipped parameters to a SITL with `radio` faults.
fn push_through(radio: RadioFaults, protocol_version: i32) -> Result<PushReport, LinkError> {
    let cfg = SimConfig {
        radio,
        protocol_version,
        ..SimConfig::default()
    };
    let report = push_to(cfg, DEFAULT_PARAMS_TOML)?;
    assert!(report.toc_size >= 5);
    Ok(report)
}

#[test]
fn pushes_params_through_a_lossy_air_without_acks_by_resending_requests() {
    let radio = RadioFaults {
        model: groundstation::sim::RadioModel::IndependentDrop,
        loss_probability: 0.2,
        ..RadioFaults::default()
    };
    let report = push_through(radio, groundstation::sim::CRTP_PROTOCOL_VERSION).expect("push");
    assert!(
        report.retries > 0,
        "a 20 % lossy radio without acks needs retries"
    );
}

#[test]
fn a_crazyradio_turns_the_same_loss_into_delay_and_needs_no_request_again() {
    let radio = RadioFaults {
        loss_probability: 0.2,
        ..RadioFaults::default()
    };
    let report = push_through(radio, groundstation::sim::CRTP_PROTOCOL_VERSION).expect("push");
    assert_eq!(report.retries, 0, "{report:?}");
    assert_eq!(report.protocol_version, 12);
}

#[test]
fn refuses_a_firmware_of_another_protocol_before_writing_anything() {
    // The links of our own fly back to release 2025.09 (protocol 10, the manual
    // setpoint's), not before: CrazySim's fork (7) would ignore every setpoint.
    let err = push_through(RadioFaults::default(), 7).expect_err("protocol 7 is refused");
    assert!(
        matches!(
            err,
            LinkError::ProtocolVersion {
                found: 7,
                min: 10,
                max: 13
            }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("nothing was written"), "{err}");
}

#[test]
fn a_firmware_older_than_the_supervisor_port_is_armed_on_the_platform_port_and_pushed() {
    use groundstation::link::crtp::SafetyPaths;
    use groundstation::link::Link;
    let fresh = SitlLink::new(Arc::new(Mutex::new(Sitl::new(SimConfig::default()))));
    assert_eq!(
        fresh.safety_paths(),
        SafetyPaths::Supervisor,
        "until it is known"
    );
    for (version, paths) in [(10, SafetyPaths::Legacy), (12, SafetyPaths::Supervisor)] {
        let cfg = SimConfig {
            protocol_version: version,
            ..SimConfig::default()
        };
        let (report, link) = push_over(cfg, DEFAULT_PARAMS_TOML).expect("pushed");
        assert_eq!(report.protocol_version, version);
        assert_eq!(link.safety_paths(), paths, "protocol {version}");
    }
}

#[test]
fn refuses_a_parameter_missing_from_the_drone() {
    let err = push_to(SimConfig::ideal(), "[kalman]\nresetEstimation = 1\n")
        .expect_err("a missing name is refused");
    assert!(
        err.to_string()
            .contains("not in this Crazyflie's parameter TOC"),
        "{err}"
    );
}
