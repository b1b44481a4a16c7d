//! A simulated ROSMASTER X3 base behind a pty: it speaks the board's protocol, turns FUNC_MOTOR
//! duties (and FUNC_MOTION twists) into wheel speeds, integrates them with the Mecanum forward
//! kinematics, and sends the board's periodic reports (speed and battery, attitude, encoders) every
//! 10 ms in turn, as the board does.

use std::f64::consts::TAU;
use std::io::{self, Read, Write};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use tracing::{debug, info};

use super::kinematics::{BodyTwist, MecanumGeometry};
use super::protocol::{Command, FrameDecoder, FrameStats, ID_TO_BOARD, Report, func};
use crate::pty::{Link, PtyDevice, is_hangup};
use crate::worker::{Shared, Worker};

/// Settings of the simulated base.
#[derive(Clone, Debug, PartialEq)]
pub struct SimBaseConfig {
    /// Geometry used by the forward kinematics.
    pub geometry: MecanumGeometry,
    /// Wheel speed at duty 100, rad/s (must match the driver's scale to close the loop).
    pub max_wheel_speed_radps: f64,
    /// Encoder counts per wheel revolution (X3 motors: 11-line hall encoder, 30:1 gear, x4
    /// quadrature = 1320; approximate).
    pub encoder_ticks_per_rev: f64,
    /// Time between two reports (the board sends one of its report kinds every 10 ms).
    pub report_period: Duration,
    /// Battery voltage reported.
    pub battery_v: f64,
    /// Firmware version answered to a version request.
    pub version: (u8, u8),
    /// Keep a symlink here pointing at the pty.
    pub link: Option<PathBuf>,
}

impl Default for SimBaseConfig {
    fn default() -> Self {
        Self {
            geometry: MecanumGeometry::default(),
            max_wheel_speed_radps: 20.0,
            encoder_ticks_per_rev: 1320.0,
            report_period: Duration::from_millis(10),
            battery_v: 12.3,
            version: (3, 5),
            link: None,
        }
    }
}

/// The simulated base's ground truth.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SimBaseState {
    /// Pose in the world frame.
    pub x_m: f64,
    /// See `x_m`.
    pub y_m: f64,
    /// See `x_m`.
    pub yaw_rad: f64,
    /// Wheel speeds now, rad/s, M1..M4.
    pub wheel_radps: [f64; 4],
    /// Encoder counts.
    pub encoders: [i32; 4],
    /// Last duties received.
    pub last_duty: [i8; 4],
    /// FUNC_MOTOR commands received.
    pub motor_commands: u64,
    /// FUNC_MOTION commands received.
    pub motion_commands: u64,
    /// Reports sent.
    pub reports_sent: u64,
    /// Frame decoder counters.
    pub frames: FrameStats,
}

struct Control {
    state: SimBaseState,
    client_path: PathBuf,
}

/// A running simulated base; dropping it stops the thread and closes the pty.
pub struct SimBase {
    worker: Worker<Control>,
    /// Removed after `worker` has stopped the thread (fields drop in order).
    link: Link,
}

impl SimBase {
    /// Opens a pty and starts the base thread.
    pub fn spawn(config: SimBaseConfig) -> io::Result<SimBase> {
        let pty = PtyDevice::open(config.link.as_deref(), Duration::from_millis(2))?;
        let link = Link::new(config.link.clone());
        let control = Control {
            state: SimBaseState::default(),
            client_path: pty.client_path().to_path_buf(),
        };
        let worker = Worker::spawn("rosmaster-sim", control, move |control| {
            run(config, pty, &control)
        })?;
        Ok(SimBase { worker, link })
    }

    /// The path a client opens (the symlink if configured).
    pub fn path(&self) -> PathBuf {
        self.link
            .or_pty(|| self.worker.shared().lock().client_path.clone())
    }

    /// Ground truth so far.
    pub fn state(&self) -> SimBaseState {
        self.worker.shared().lock().state.clone()
    }
}

fn to_i16(v: f64) -> i16 {
    v.round().clamp(f64::from(i16::MIN), f64::from(i16::MAX)) as i16
}

fn run(config: SimBaseConfig, mut pty: PtyDevice, control: &Shared<Control>) {
    let mut decoder = FrameDecoder::new(ID_TO_BOARD);
    let mut buf = [0u8; 256];
    let mut out: Vec<u8> = Vec::with_capacity(256);
    let mut reports_on = true;
    let mut next_report = Instant::now();
    let mut report_kind = 0u8;
    let mut last = Instant::now();
    let mut ticks = [0.0f64; 4];
    let max_w = config.max_wheel_speed_radps;
    while !control.stopping() {
        match pty.port().read(&mut buf) {
            Ok(n) => {
                let mut c = control.lock();
                let st = &mut c.state;
                decoder.feed(&buf[..n], |function, payload| {
                    match Command::parse(function, payload) {
                        Ok(Command::Motor(d)) => {
                            st.last_duty = d;
                            st.motor_commands += 1;
                            st.wheel_radps =
                                d.map(|v| f64::from(v.clamp(-100, 100)) / 100.0 * max_w);
                        }
                        Ok(Command::Motion {
                            vx_mmps,
                            vy_mmps,
                            wz_mradps,
                            ..
                        }) => {
                            st.motion_commands += 1;
                            let t = BodyTwist {
                                vx_mps: f64::from(vx_mmps) / 1000.0,
                                vy_mps: f64::from(vy_mmps) / 1000.0,
                                wz_radps: f64::from(wz_mradps) / 1000.0,
                            };
                            st.wheel_radps =
                                config.geometry.inverse(&t).map(|w| w.clamp(-max_w, max_w));
                        }
                        Ok(Command::AutoReport { enable, .. }) => reports_on = enable,
                        Ok(Command::Request { function, .. }) if function == func::VERSION => {
                            let (major, minor) = config.version;
                            out.extend_from_slice(&Report::Version { major, minor }.encode());
                        }
                        Ok(other) => debug!(command = ?other, "ignored board command"),
                        Err(e) => debug!(error = %e, "bad board command"),
                    }
                });
                st.frames = decoder.stats();
            }
            Err(e) if e.kind() == io::ErrorKind::TimedOut => {}
            Err(e) if is_hangup(&e) => {
                // No client: the wheels keep their last command, as the board does.
                std::thread::sleep(Duration::from_millis(5));
            }
            Err(e) => {
                info!(error = %e, "simulated base read failed");
                std::thread::sleep(Duration::from_millis(5));
            }
        }
        // Integrate the wheels since the last step.
        let now = Instant::now();
        let dt = now.duration_since(last).as_secs_f64();
        last = now;
        let twist = {
            let mut c = control.lock();
            let st = &mut c.state;
            let twist = config.geometry.forward(st.wheel_radps);
            let yaw_mid = st.yaw_rad + 0.5 * twist.wz_radps * dt;
            let (s, co) = yaw_mid.sin_cos();
            st.x_m += (co * twist.vx_mps - s * twist.vy_mps) * dt;
            st.y_m += (s * twist.vx_mps + co * twist.vy_mps) * dt;
            st.yaw_rad = (st.yaw_rad + twist.wz_radps * dt).rem_euclid(TAU);
            for ((t, w), e) in ticks.iter_mut().zip(st.wheel_radps).zip(&mut st.encoders) {
                *t += w * dt / TAU * config.encoder_ticks_per_rev;
                *e = t.round() as i32;
            }
            twist
        };
        if reports_on && now >= next_report {
            next_report = now + config.report_period;
            let st = control.lock().state.clone();
            let r = match report_kind {
                0 => Report::Speed {
                    vx_mmps: to_i16(twist.vx_mps * 1000.0),
                    vy_mmps: to_i16(twist.vy_mps * 1000.0),
                    wz_mradps: to_i16(twist.wz_radps * 1000.0),
                    battery_dv: (config.battery_v * 10.0).round().clamp(0.0, 255.0) as u8,
                },
                1 => {
                    // Yaw wrapped to (-pi, pi] as an attitude estimate reports it.
                    let yaw =
                        (st.yaw_rad + std::f64::consts::PI).rem_euclid(TAU) - std::f64::consts::PI;
                    Report::Attitude {
                        roll: 0,
                        pitch: 0,
                        yaw: to_i16(yaw * 10_000.0),
                    }
                }
                _ => Report::Encoders(st.encoders),
            };
            report_kind = (report_kind + 1) % 3;
            out.extend_from_slice(&r.encode());
            control.lock().state.reports_sent += 1;
        }
        if !out.is_empty() {
            match pty.port().write(&out) {
                Ok(n) => {
                    out.drain(..n);
                }
                Err(_) => out.clear(),
            }
            if out.len() > 4096 {
                out.clear();
            }
        }
    }
}
