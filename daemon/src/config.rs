//! sonicd's configuration: `config/sonicd.toml` is embedded as the defaults; a file given at start
//! overrides any subset of it. Unknown fields and out-of-range values are errors naming the field.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::Context;
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use sonic_ipc::Mode;
use sonic_models::actuation::ActuatorConfig;
pub use sonic_models::config::ConfigError;
use sonic_models::config::{self, Layer, Renamed, Validate, check_range};
use sonic_models::pipeline::PerceptionConfig;

/// The shipped configuration, which is also the set of defaults.
pub const DEFAULT_TOML: &str = include_str!("../../config/sonicd.toml");

/// Robot geometry and limits.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RobotConfig {
    /// Robot radius.
    pub radius_m: f64,
    /// Speed limit after the policy.
    pub max_speed_mps: f64,
    /// Comfort acceleration limit.
    pub max_accel_mps2: f64,
    /// Deceleration limit of normal driving: how fast each axis may slow towards rest. Absent,
    /// as in the configs recorded before the field existed: `max_accel_mps2` (see
    /// [`RobotConfig::decel_mps2`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_decel_mps2: Option<f64>,
    /// Stops reach zero within this time.
    pub stop_within_s: f64,
    /// Margin of the person-too-close stop.
    pub person_margin_m: f64,
    /// What the person-too-close stop stops. Absent, as in the configs recorded in logs and
    /// checkpoints before the field existed: [`PersonStop::Always`], what they ran with (the
    /// embedded defaults say `approaching`).
    #[serde(default = "PersonStop::before_the_field")]
    pub person_stop: PersonStop,
}

impl RobotConfig {
    /// The deceleration limit in force: `max_decel_mps2`, or `max_accel_mps2` where left out.
    pub fn decel_mps2(&self) -> f64 {
        self.max_decel_mps2.unwrap_or(self.max_accel_mps2)
    }
}

/// What the supervisor stops while a person is within `person_margin_m` of the robot.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum PersonStop {
    /// Motion that closes on the person: the stop holds while the decided velocity or the
    /// base's measured velocity has a component towards any such person above
    /// [`APPROACH_TOLERANCE_MPS`]; moving away (or sideways) is let through.
    Approaching,
    /// Any motion: the robot stands while the person is that close.
    Always,
}

impl PersonStop {
    /// The stop of a config written before `person_stop` existed.
    fn before_the_field() -> Self {
        PersonStop::Always
    }
}

/// Closing speed on a too-close person below which [`PersonStop::Approaching`] lets a velocity
/// through (odometry noise of a base at rest stays under it).
pub const APPROACH_TOLERANCE_MPS: f64 = 0.02;

/// Mecanum base geometry.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BaseConfig {
    /// Wheel radius.
    pub wheel_radius_m: f64,
    /// Half the distance between front and rear axles.
    pub half_wheelbase_m: f64,
    /// Half the distance between left and right wheels.
    pub half_track_m: f64,
    /// Wheel speed limit.
    pub max_wheel_radps: f64,
}

/// Loop rates.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RatesConfig {
    /// Actuation rate.
    pub actuation_hz: f64,
    /// Decision period without a model.
    pub decision_dt_s: f64,
    /// Expected scan rate.
    pub scan_hz: f64,
}

/// Serial devices.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DevicesConfig {
    /// RPLIDAR serial port.
    pub lidar: String,
    /// Motor board serial port.
    pub motor: String,
}

/// The policy.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    /// ONNX policy file; left out, the built-in `planner` drives.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<PathBuf>,
    /// The built-in planner without a model.
    pub planner: BuiltIn,
    /// ORCA and MPC planners: every person is planned around with at least this radius.
    pub planner_person_radius_m: f64,
    /// ORCA planner: predicted positions of each person that are agents besides the current one.
    pub orca_predicted_steps: u32,
}

/// The planners built into the binary, used when `policy.model` is left out.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum BuiltIn {
    /// The shipped SoNIC (w/ CV) policy, `models/assets/sonic-cv.onnx`, whose bytes are in
    /// the binary ([`SONIC_POLICY`]).
    Sonic,
    /// ORCA on the predicted people.
    Orca,
    /// The constant-velocity planner (the trainer's teacher) on the predicted people.
    Mpc,
}

/// The shipped SoNIC (w/ CV) policy file, built into the binary (`policy.planner = "sonic"`).
pub const SONIC_POLICY: &[u8] = include_bytes!("../../models/assets/sonic-cv.onnx");

/// How errors and records name the built-in policy.
pub const SONIC_POLICY_NAME: &str = "built-in models/assets/sonic-cv.onnx";

/// A policy file's contents (read, or the built-in bytes) and its name.
pub type PolicyFile = (std::borrow::Cow<'static, [u8]>, String);

impl PolicyConfig {
    /// The name of the configured policy file: `model`, else the built-in SoNIC policy's when
    /// `planner` is `sonic`; `None` for the ORCA and MPC planners.
    pub fn file_name(&self) -> Option<String> {
        match &self.model {
            Some(path) => Some(path.display().to_string()),
            None => (self.planner == BuiltIn::Sonic).then(|| SONIC_POLICY_NAME.to_owned()),
        }
    }

    /// The configured policy file's contents and name ([`Self::file_name`]).
    pub fn file(&self) -> anyhow::Result<Option<PolicyFile>> {
        let Some(name) = self.file_name() else {
            return Ok(None);
        };
        let Some(path) = &self.model else {
            return Ok(Some((SONIC_POLICY.into(), name)));
        };
        let bytes = std::fs::read(path).with_context(|| format!("policy.model = {name}"))?;
        Ok(Some((bytes.into(), name)))
    }
}

/// Operating modes.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ModesConfig {
    /// Mode at start-up.
    #[serde(serialize_with = "mode_name", deserialize_with = "mode_named")]
    pub initial: Mode,
    /// Look-ahead of the long-range mode's goal.
    pub long_range_ahead_m: f64,
    /// Teleop dead-man timeout.
    pub manual_timeout_s: f64,
    /// Goals farther than this from the world origin are refused.
    pub workspace_radius_m: f64,
}

/// Supervisor thresholds.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SupervisorConfig {
    /// Scan staleness, in scan periods.
    pub stale_scan_periods: f64,
    /// Prediction staleness.
    pub stale_predictions_s: f64,
    /// Decision staleness.
    pub stale_decision_s: f64,
    /// Motor board timeout.
    pub motor_timeout_s: f64,
    /// Heartbeat timeout.
    pub dead_node_s: f64,
}

/// The mcap recorder.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RecorderConfig {
    /// Record at all.
    pub enabled: bool,
    /// Log folder.
    pub dir: PathBuf,
    /// Rotate files at this size.
    pub max_file_mb: u64,
}

/// Realtime settings of the control threads ([`crate::rt`]); each refused one is a warning.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RealtimeConfig {
    /// SCHED_FIFO priority (1-99); 0 leaves the threads SCHED_OTHER.
    pub fifo_priority: u8,
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)`.
    pub lock_memory: bool,
    /// CPUs the control threads run on; empty: every CPU.
    pub cpus: Vec<u16>,
    /// Apply under `--sim` too.
    pub in_sim: bool,
}

/// Everything sonicd reads at start.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Robot.
    pub robot: RobotConfig,
    /// Base.
    pub base: BaseConfig,
    /// Rates.
    pub rates: RatesConfig,
    /// Devices.
    pub devices: DevicesConfig,
    /// Policy.
    pub policy: PolicyConfig,
    /// Modes.
    pub modes: ModesConfig,
    /// Supervisor.
    pub supervisor: SupervisorConfig,
    /// Recorder.
    pub recorder: RecorderConfig,
    /// Realtime scheduling, memory locking, CPU affinity.
    pub realtime: RealtimeConfig,
    /// Perception stages (defaults of `sonic-models`).
    #[serde(default)]
    pub perception: PerceptionConfig,
}

fn mode_name<S: Serializer>(mode: &Mode, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_str(mode.name())
}

fn mode_named<'de, D: Deserializer<'de>>(d: D) -> Result<Mode, D::Error> {
    let name = String::deserialize(d)?;
    Mode::from_name(&name).ok_or_else(|| {
        let names: Vec<_> = Mode::ALL.iter().map(|m| m.name()).collect();
        serde::de::Error::custom(format!(
            "unknown mode `{name}`: expected one of {}",
            names.join(", ")
        ))
    })
}

/// Fields renamed since the last release: their old names still load, with a warning.
const RENAMED: &[Renamed] = &[Renamed {
    old: "policy.orca_person_radius_m",
    new: "policy.planner_person_radius_m",
}];

impl Validate for Config {
    fn validate(&self) -> Result<(), ConfigError> {
        Config::validate(self)
    }
}

impl Config {
    /// `[robot]` of the embedded defaults.
    pub fn default_robot() -> RobotConfig {
        // The embedded defaults load (`the_shipped_file_is_the_embedded_default_and_is_valid`).
        Self::embedded()
            .expect("the embedded defaults are a valid config")
            .robot
    }

    /// The embedded defaults.
    pub fn embedded() -> Result<Self, ConfigError> {
        Self::from_layers(&[])
    }

    /// The defaults overlaid with the file at `path`.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = config::read(path)?;
        Self::from_overrides(&path.display().to_string(), &text)
    }

    /// The defaults overlaid with `text` (TOML) from `origin`.
    pub fn from_overrides(origin: &str, text: &str) -> Result<Self, ConfigError> {
        Self::from_layers(&[(origin, text)])
    }

    /// The defaults overlaid with each `(origin, text)` in turn (a recording's config, then the
    /// file `sonicd replay --config` lays over it). An error names the file that causes it, the
    /// line there and the field. An old field name, or `policy.model = ""` for no model, loads
    /// with a warning.
    pub fn from_layers(layers: &[(&str, &str)]) -> Result<Self, ConfigError> {
        // Parsed once per process: a load then costs the layers' parse and one read.
        static BASE: OnceLock<Result<config::Base<'static>, ConfigError>> = OnceLock::new();
        let base = BASE.get_or_init(|| {
            let layer = Layer {
                origin: "embedded defaults",
                text: DEFAULT_TOML,
            };
            config::Base::parse::<Config>(layer, RENAMED)
        });
        let layers: Vec<Layer> = layers
            .iter()
            .map(|&(origin, text)| Layer { origin, text })
            .collect();
        let mut loaded =
            config::load_over::<Config>(base.as_ref().map_err(Clone::clone)?, &layers, RENAMED)?;
        if loaded.config.policy.model.as_deref() == Some(Path::new("")) {
            loaded.config.policy.model = None;
            loaded.warnings.push(
                "config: `policy.model = \"\"` is deprecated, leave `model` out for no model file"
                    .to_owned(),
            );
        }
        for w in &loaded.warnings {
            tracing::warn!("{w}");
        }
        Ok(loaded.config)
    }

    /// Every value as TOML: `Config::from_overrides(origin, &cfg.to_toml())` gives `cfg` back
    /// whatever the embedded defaults are (the recorder stores it for replay).
    /// Fails only for an integer beyond TOML's 64-bit signed range.
    pub fn to_toml(&self) -> Result<String, toml::ser::Error> {
        toml::to_string(self)
    }

    /// Checks every value's range.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let r = &self.robot;
        check_range("robot.radius_m", r.radius_m, 0.05, 2.0)?;
        check_range("robot.max_speed_mps", r.max_speed_mps, 0.0, 3.0)?;
        check_range("robot.max_accel_mps2", r.max_accel_mps2, 0.01, 20.0)?;
        if let Some(d) = r.max_decel_mps2 {
            check_range("robot.max_decel_mps2", d, 0.01, 20.0)?;
        }
        check_range("robot.stop_within_s", r.stop_within_s, 0.01, 2.0)?;
        check_range("robot.person_margin_m", r.person_margin_m, 0.0, 2.0)?;
        let b = &self.base;
        check_range("base.wheel_radius_m", b.wheel_radius_m, 0.005, 0.5)?;
        check_range("base.half_wheelbase_m", b.half_wheelbase_m, 0.01, 2.0)?;
        check_range("base.half_track_m", b.half_track_m, 0.01, 2.0)?;
        check_range("base.max_wheel_radps", b.max_wheel_radps, 0.1, 500.0)?;
        let q = &self.rates;
        check_range("rates.actuation_hz", q.actuation_hz, 1.0, 1000.0)?;
        check_range("rates.decision_dt_s", q.decision_dt_s, 0.01, 2.0)?;
        check_range("rates.scan_hz", q.scan_hz, 1.0, 50.0)?;
        // A stop needs a period to be seen, one to reach the board and one of margin (see
        // `actuator`).
        check_range(
            "robot.stop_within_s",
            r.stop_within_s,
            3.0 * self.actuation_period_s(),
            2.0,
        )?;
        let p = &self.policy;
        check_range(
            "policy.planner_person_radius_m",
            p.planner_person_radius_m,
            0.0,
            2.0,
        )?;
        check_range(
            "policy.orca_predicted_steps",
            f64::from(p.orca_predicted_steps),
            0.0,
            sonic_models::predict::PRED_STEPS as f64,
        )?;
        let m = &self.modes;
        check_range("modes.long_range_ahead_m", m.long_range_ahead_m, 0.5, 50.0)?;
        check_range("modes.manual_timeout_s", m.manual_timeout_s, 0.01, 10.0)?;
        check_range("modes.workspace_radius_m", m.workspace_radius_m, 1.0, 1e4)?;
        let s = &self.supervisor;
        check_range(
            "supervisor.stale_scan_periods",
            s.stale_scan_periods,
            1.0,
            100.0,
        )?;
        check_range(
            "supervisor.stale_predictions_s",
            s.stale_predictions_s,
            0.01,
            10.0,
        )?;
        check_range(
            "supervisor.stale_decision_s",
            s.stale_decision_s,
            0.01,
            10.0,
        )?;
        check_range("supervisor.motor_timeout_s", s.motor_timeout_s, 0.01, 10.0)?;
        check_range("supervisor.dead_node_s", s.dead_node_s, 0.05, 60.0)?;
        check_range(
            "recorder.max_file_mb",
            self.recorder.max_file_mb as f64,
            1.0,
            1e6,
        )?;
        check_range(
            "realtime.fifo_priority",
            f64::from(self.realtime.fifo_priority),
            0.0,
            99.0,
        )?;
        for &cpu in &self.realtime.cpus {
            check_range(
                "realtime.cpus",
                f64::from(cpu),
                0.0,
                libc::CPU_SETSIZE as f64 - 1.0,
            )?;
        }
        self.actuator().validate()
    }

    /// Age of the newest scan (from its stamp, the revolution's first point) beyond which it is
    /// stale: `stale_scan_periods` after the revolution completed, one period after its stamp.
    pub fn stale_scan_s(&self) -> f64 {
        (self.supervisor.stale_scan_periods + 1.0) / self.rates.scan_hz
    }

    /// Actuation period.
    pub fn actuation_period_s(&self) -> f64 {
        1.0 / self.rates.actuation_hz
    }

    /// The actuator stage's settings: the speed limit, and as its per-axis change limit the braking
    /// step that gets zero to the board from full speed within `stop_within_s` of a fault (the
    /// comfort acceleration is applied before it, see `nodes::actuation`). The budget holds one
    /// control period for the supervisor to see the fault, the braking commands (the first sent
    /// at once, the last one zero), one period for the motor driver's next send and one of margin
    /// for scheduling and the serial line.
    pub fn actuator(&self) -> ActuatorConfig {
        let periods = (self.robot.stop_within_s / self.actuation_period_s() - 2.0)
            .floor()
            .max(1.0);
        ActuatorConfig {
            max_speed_mps: self.robot.max_speed_mps,
            max_delta_mps: self.robot.max_speed_mps / periods,
            wheel_radius_m: self.base.wheel_radius_m,
            half_wheelbase_m: self.base.half_wheelbase_m,
            half_track_m: self.base.half_track_m,
            max_wheel_radps: self.base.max_wheel_radps,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_embedded_defaults_drive_with_the_shipped_sonic_policy() {
        let cfg = Config::embedded().unwrap();
        let shipped = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../models/assets/sonic-cv.onnx"
        );
        let (bytes, name) = cfg.policy.file().unwrap().unwrap();
        assert_eq!(&bytes[..], &std::fs::read(shipped).unwrap()[..]);
        assert_eq!(name, SONIC_POLICY_NAME);
        // A file wins over the built-in planner; ORCA and MPC need none.
        let file = PolicyConfig {
            model: Some(shipped.into()),
            planner: BuiltIn::Mpc,
            ..cfg.policy.clone()
        };
        assert_eq!(file.file().unwrap().unwrap().1, shipped);
        for planner in [BuiltIn::Orca, BuiltIn::Mpc] {
            let p = PolicyConfig {
                planner,
                ..cfg.policy.clone()
            };
            assert!(p.file().unwrap().is_none());
        }
        let missing = PolicyConfig {
            model: Some("/nonexistent/policy.onnx".into()),
            ..cfg.policy
        };
        let err = format!("{:#}", missing.file().unwrap_err());
        assert!(
            err.contains("policy.model = /nonexistent/policy.onnx"),
            "{err}"
        );
    }

    #[test]
    fn the_shipped_file_is_the_embedded_default_and_is_valid() {
        let cfg = Config::embedded().unwrap();
        let file = Config::load(Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../config/sonicd.toml"
        )))
        .unwrap();
        assert_eq!(cfg, file);
        assert_eq!(cfg.robot.max_speed_mps, 0.7);
    }

    #[test]
    fn old_names_and_an_empty_model_still_load() {
        let old = "[policy]\nmodel = \"\"\norca_person_radius_m = 0.4\n";
        let cfg = Config::from_overrides("old.toml", old).unwrap();
        assert_eq!(cfg.policy.planner_person_radius_m, 0.4);
        assert_eq!(cfg.policy.model, None);
        let e = Config::from_overrides("old.toml", "[policy]\norca_person_radius_m = 9.0\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("old.toml line 2") && e.contains("planner_person_radius_m"),
            "{e}"
        );
    }

    #[test]
    fn overrides_keep_the_other_defaults() {
        let cfg = Config::from_overrides("t", "[robot]\nmax_speed_mps = 0.5\n").unwrap();
        assert_eq!(cfg.robot.max_speed_mps, 0.5);
        assert_eq!(cfg.robot.radius_m, 0.3);
        assert_eq!(cfg.rates.actuation_hz, 50.0);
    }

    #[test]
    fn bad_values_name_their_field() {
        let cases = [
            ("[robot]\nmax_speed_mps = -1.0\n", "robot.max_speed_mps"),
            ("[rates]\nactuation_hz = nan\n", "rates.actuation_hz"),
            ("[robot]\nwarp = 9\n", "warp"),
            ("[modes]\ninitial = \"dance\"\n", "modes.initial"),
            ("[policy]\nplanner = \"rrt\"\n", "planner"),
            ("[robot]\nstop_within_s = 0.05\n", "robot.stop_within_s"),
            ("[robot]\nmax_decel_mps2 = 0.0\n", "robot.max_decel_mps2"),
            (
                "[realtime]\nfifo_priority = 120\n",
                "realtime.fifo_priority",
            ),
            ("[realtime]\ncpus = [0, 4096]\n", "realtime.cpus"),
            ("[robot]\nradius_m = \"big\"\n", "radius_m"),
            ("not toml at all [", "t"),
        ];
        for (text, field) in cases {
            let e = Config::from_overrides("t", text).unwrap_err().to_string();
            assert!(e.contains(field), "{text:?}: {e}");
        }
    }

    #[test]
    fn a_stop_reaches_the_board_within_the_configured_time() {
        let cfg = Config::embedded().unwrap();
        let a = cfg.actuator();
        // Braking commands from full speed, the last one zero.
        let commands = (cfg.robot.max_speed_mps / a.max_delta_mps).ceil();
        // A period to see the fault, the commands after the first, a period to the board, one of
        // margin.
        let ticks = 1.0 + (commands - 1.0) + 1.0 + 1.0;
        assert!(ticks * cfg.actuation_period_s() <= cfg.robot.stop_within_s + 1e-9);
    }

    #[test]
    fn a_scan_is_stale_only_after_its_successor_is_overdue() {
        let cfg = Config::embedded().unwrap();
        // Stamped at its first point, the newest revolution is up to two periods old just before
        // the next one completes: that is normal running.
        assert!(cfg.stale_scan_s() > 2.0 / cfg.rates.scan_hz);
    }
}
