//! Recorder throughput: one second of a typical run (10 Hz scans of 720 points, odometry and
//! wheels at 50 Hz, 10 people tracked and predicted, decisions at 4 Hz, health at 1 Hz) written to
//! a file, with and without the Foxglove channels. Reports messages/s (ipc messages, not mcap
//! messages) and MB/s of file written.

use std::hint::black_box;
use std::path::PathBuf;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use sonic_ipc::*;
use sonicd::record::{LoggedMessage, Recorder, RecorderConfig};

/// One second of ipc traffic, in stamp order.
fn one_second() -> Vec<LoggedMessage> {
    let mut out = Vec::new();
    let header = |seq: u64, t_ms: u64| Header {
        seq,
        stamp_ns: t_ms * 1_000_000,
        source_stamp_ns: t_ms / 100 * 100 * 1_000_000,
        ..Header::default()
    };
    for t_ms in (0..1000).step_by(20) {
        let s = t_ms / 20;
        let f = t_ms as f32 * 1e-3;
        if t_ms % 100 == 0 {
            let k = t_ms / 100;
            let mut scan = Scan {
                header: header(k, t_ms),
                count: 720,
                ..Scan::default()
            };
            for (i, p) in scan.points[..720].iter_mut().enumerate() {
                *p = ScanPoint {
                    angle_rad: i as f32 * std::f32::consts::TAU / 720.0,
                    range_m: 2.0 + (i as f32 * 0.37 + f).sin() * 1.5,
                    quality: 47,
                };
            }
            out.push(LoggedMessage::Scan(Box::new(scan)));
            let mut det = Detections {
                header: header(k, t_ms),
                count: 10,
                ..Detections::default()
            };
            let mut tracks = Tracks {
                header: header(k, t_ms),
                count: 10,
                ..Tracks::default()
            };
            let mut pred = Predictions {
                header: header(k, t_ms),
                count: 10,
                ..Predictions::default()
            };
            for i in 0..10 {
                let (x, y) = (i as f32 - 5.0 + f, (i as f32 * 0.7).cos() * 3.0);
                det.items[i] = Detection {
                    pos_m: [x, y],
                    confidence: 0.9,
                };
                tracks.items[i] = Track {
                    id: i as u64,
                    pos_m: [x, y],
                    vel_mps: [1.0, 0.1],
                    radius_m: 0.3,
                    observed: 1,
                    reported: 1,
                    reserved: 0,
                };
                pred.items[i] = Prediction {
                    id: i as u64,
                    pos_m: [x, y],
                    radius_m: 0.3,
                    reported: 1,
                    future_m: std::array::from_fn(|h| [x + 0.25 * h as f32, y]),
                    uncertainty_m: std::array::from_fn(|h| 0.1 * (h + 1) as f32),
                };
            }
            out.push(LoggedMessage::Detections(Box::new(det)));
            out.push(LoggedMessage::Tracks(Box::new(tracks)));
            out.push(LoggedMessage::Predictions(Box::new(pred)));
        }
        if t_ms % 250 == 0 {
            out.push(LoggedMessage::Decision(Decision {
                header: header(t_ms / 250, t_ms),
                mode: 1,
                vel_mps: [0.8, 0.1],
                goal_m: [10.0, 0.0],
                people: 10,
                policy_ok: 1,
            }));
        }
        out.push(LoggedMessage::Odometry(Odometry {
            header: header(s, t_ms),
            pos_m: [f, 0.0],
            yaw_rad: 0.1 * f,
            vel_mps: [1.0, 0.0],
            wheels_rad_s: [10.0; 4],
            battery_v: 12.1,
        }));
        out.push(LoggedMessage::Wheels(WheelCommand {
            header: header(s, t_ms),
            wheels_rad_s: [10.0; 4],
            base_vel: [1.0, 0.0, 0.0],
            stop_faults: 0,
        }));
        if t_ms == 0 {
            out.push(LoggedMessage::Health(Box::new(Health {
                header: header(0, t_ms),
                stage_count: 4,
                ..Health::default()
            })));
        }
    }
    out
}

/// Records `seconds` copies of `second` (stamps shifted), returning the bytes written.
fn record(dir: &PathBuf, second: &[LoggedMessage], seconds: u64, config: &RecorderConfig) -> u64 {
    let mut rec = Recorder::create(dir, "bench", config.clone()).expect("create");
    for s in 0..seconds {
        for m in second {
            let mut m = m.clone();
            shift(&mut m, s * 1_000_000_000);
            rec.record_logged(black_box(&m)).expect("record");
        }
    }
    rec.finish().expect("finish").bytes
}

fn shift(m: &mut LoggedMessage, dt_ns: u64) {
    let h = match m {
        LoggedMessage::Scan(m) => &mut m.header,
        LoggedMessage::Odometry(m) => &mut m.header,
        LoggedMessage::Detections(m) => &mut m.header,
        LoggedMessage::Tracks(m) => &mut m.header,
        LoggedMessage::Predictions(m) => &mut m.header,
        LoggedMessage::Decision(m) => &mut m.header,
        LoggedMessage::Wheels(m) => &mut m.header,
        LoggedMessage::Command(m) => &mut m.header,
        LoggedMessage::Health(m) => &mut m.header,
        LoggedMessage::Clock(m) => m,
    };
    h.stamp_ns += dt_ns;
    h.source_stamp_ns += dt_ns;
}

fn bench(c: &mut Criterion) {
    let dir = std::env::temp_dir().join(format!("sonicd-record-bench-{}", std::process::id()));
    let second = one_second();
    const SECONDS: u64 = 10;
    for (name, foxglove) in [("foxglove", true), ("raw_only", false)] {
        let config = RecorderConfig {
            foxglove,
            ..RecorderConfig::default()
        };
        let bytes = record(&dir, &second, SECONDS, &config);
        let messages = second.len() as u64 * SECONDS;
        let mut g = c.benchmark_group(format!("recorder/{name}"));
        g.sample_size(10);
        g.throughput(Throughput::Elements(messages));
        g.bench_function("messages", |b| {
            b.iter(|| record(&dir, &second, SECONDS, &config))
        });
        g.throughput(Throughput::BytesDecimal(bytes));
        g.bench_function("file_bytes", |b| {
            b.iter(|| record(&dir, &second, SECONDS, &config))
        });
        g.finish();
        println!(
            "recorder/{name}: {messages} ipc messages over {SECONDS} s of log -> {bytes} bytes \
             ({:.1} kB per second of log)",
            bytes as f64 / SECONDS as f64 / 1e3
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

criterion_group!(benches, bench);
criterion_main!(benches);
