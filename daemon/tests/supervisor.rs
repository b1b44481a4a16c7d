//! The supervisor's person-too-close stop: which motion it stops while a person is within the
//! margin (`[robot] person_stop`), through `SupervisorCore`, the core the supervisor node, the
//! simulator's stack and the training environment all run.

use sonic_ipc as ipc;
use sonicd::config::Config;
use sonicd::nodes::SupervisorCore;

const NOW_NS: u64 = 1_000_000_000;

/// A supervisor whose data is all fresh at `NOW_NS`, the robot at the origin moving at
/// `base_vel`, one reported person of radius 0.3 m centred at `person`, and the decision
/// `decided`; whether its verdict holds the person-too-close stop.
fn stops(config: &str, person: [f32; 2], base_vel: [f32; 2], decided: [f32; 2]) -> bool {
    let cfg = Config::from_overrides("test", config).unwrap();
    let mut core = SupervisorCore::new(&cfg);
    let header = ipc::Header {
        stamp_ns: NOW_NS,
        ..Default::default()
    };
    core.on_scan(&ipc::Scan {
        header,
        ..Default::default()
    });
    core.on_odom(&ipc::Odometry {
        header,
        vel_mps: base_vel,
        ..Default::default()
    });
    let mut tracks = ipc::Tracks {
        header,
        count: 1,
        items: [ipc::Track::default(); ipc::MAX_PEOPLE],
    };
    tracks.items[0] = ipc::Track {
        id: 1,
        pos_m: person,
        radius_m: 0.3,
        reported: 1,
        ..Default::default()
    };
    core.on_tracks(&tracks);
    core.on_predictions(&ipc::Predictions {
        header,
        ..Default::default()
    });
    core.on_decision(&ipc::Decision {
        header,
        vel_mps: decided,
        policy_ok: 1,
        ..Default::default()
    });
    let faults = core.faults(NOW_NS);
    assert_eq!(
        faults & !(ipc::Fault::PersonTooClose as u32),
        0,
        "only the person-too-close stop may be on: {:?}",
        ipc::Fault::in_bits(faults).collect::<Vec<_>>()
    );
    faults != 0
}

/// A person whose edge is 0.05 m from the robot's, straight ahead on +x (inside the 0.1 m margin).
const CLOSE: [f32; 2] = [0.65, 0.0];
const STILL: [f32; 2] = [0.0, 0.0];

#[test]
fn the_default_stop_holds_motion_towards_a_close_person_and_lets_the_robot_move_away() {
    // Towards the person: stopped, whether decided or still under way.
    assert!(stops("", CLOSE, STILL, [0.5, 0.0]));
    assert!(stops("", CLOSE, STILL, [0.3, 0.3]));
    assert!(stops("", CLOSE, [0.4, 0.0], [-0.5, 0.0]));
    // Away or sideways, from rest: let through.
    assert!(!stops("", CLOSE, STILL, [-0.5, 0.0]));
    assert!(!stops("", CLOSE, STILL, [0.0, 0.6]));
    assert!(!stops("", CLOSE, STILL, STILL));
    // A closing speed within the tolerance (odometry noise at rest) is let through.
    assert!(!stops("", CLOSE, [0.015, 0.0], [-0.5, 0.0]));
    // A NaN decision counts as closing.
    assert!(stops("", CLOSE, STILL, [f32::NAN, 0.0]));
    // A person on the robot's centre has no direction away from them.
    assert!(stops("", [0.0, 0.0], STILL, [-0.5, 0.0]));
    // Outside the margin (edge 0.15 m away), nothing stops.
    assert!(!stops("", [0.75, 0.0], STILL, [0.5, 0.0]));
}

#[test]
fn the_always_stop_holds_any_motion_while_a_person_is_close() {
    let always = "[robot]\nperson_stop = \"always\"\n";
    assert!(stops(always, CLOSE, STILL, [-0.5, 0.0]));
    assert!(stops(always, CLOSE, STILL, STILL));
    assert!(!stops(always, [0.75, 0.0], STILL, [0.5, 0.0]));
}

#[test]
fn a_wrong_person_stop_is_refused_naming_the_field() {
    let e = Config::from_overrides("test.toml", "[robot]\nperson_stop = \"never\"\n")
        .unwrap_err()
        .to_string();
    assert!(e.contains("test.toml") && e.contains("person_stop"), "{e}");
}
