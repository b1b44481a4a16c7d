//! Per-tick latency of the node cores, stage by stage, on the scans of the simulator's world (20
//! people, the simulated RPLIDAR) as `sonicd --sim` runs them (`sonicd::stack`): the ORCA stack
//! drives the robot through the crowd, and the ONNX decision core decides on the same predictions
//! and odometry each step. Wall time and the thread's CPU time of every call (the CPU time leaves
//! out the time the thread waited for a core on a loaded machine), p50 / p99 / p99.99 / max over the steps
//! after a warm-up. The chain is perception + prediction + decision with the ONNX policy, measured
//! as one interval per step (the goal: p99 < 1 ms).
//!
//! The row "allocator in decision-onnx" is the time the ONNX decision spent inside the system
//! allocator (tract allocates every op's output: 128 allocations a decision), each call timed.
//!
//! `cargo bench -p sonicd --bench tick` (`SONIC_BENCH_STEPS=N` for another step count).

use std::time::Instant;

use sonic_alloc_count::{CountingAlloc, allocator_time_during};
use sonicd::config::BuiltIn;
use sonicd::runtime::clock_ns;
use sonicd::stack::{stand_in_with_onnx, start_episode};

const WARM_UP_STEPS: usize = 200;

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

/// Wall and CPU microseconds of every call of one stage.
#[derive(Default)]
struct Samples {
    wall_us: Vec<f64>,
    cpu_us: Vec<f64>,
}

impl Samples {
    /// Runs `f`, recording its times when `keep`.
    fn time<R>(&mut self, keep: bool, f: impl FnOnce() -> R) -> R {
        let (wall, cpu) = (Instant::now(), clock_ns(libc::CLOCK_THREAD_CPUTIME_ID));
        let r = f();
        let cpu_ns = clock_ns(libc::CLOCK_THREAD_CPUTIME_ID) - cpu;
        if keep {
            self.wall_us.push(wall.elapsed().as_secs_f64() * 1e6);
            self.cpu_us.push(cpu_ns as f64 * 1e-3);
        }
        r
    }

    fn row(&mut self, name: &str) -> String {
        let [w, c] = [&mut self.wall_us, &mut self.cpu_us].map(|v| {
            if v.iter().all(|x| x.is_nan()) {
                return "- | - | - | -".to_owned();
            }
            v.sort_unstable_by(f64::total_cmp);
            let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
            format!(
                "{:.1} | {:.1} | {:.1} | {:.1}",
                q(0.5),
                q(0.99),
                q(0.9999),
                v.last().copied().unwrap_or(0.0)
            )
        });
        format!("| {name} | {w} | {c} | {} |", self.wall_us.len())
    }
}

fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|e| format!("unknown ({e})"))
}

fn main() -> anyhow::Result<()> {
    let steps: usize = match std::env::var("SONIC_BENCH_STEPS") {
        Ok(v) => v.parse()?,
        Err(_) => 10_000,
    };
    let model = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../models/assets/sonic-cv.onnx"
    );
    let (mut stack, mut sim, mut onnx) = stand_in_with_onnx(BuiltIn::Orca, model.as_ref())?;

    let names = [
        "perception",
        "prediction",
        "decision-onnx",
        "decision-orca",
        "actuation",
        "chain: perception + prediction + decision-onnx",
        "allocator in decision-onnx",
    ];
    let mut samples: [Samples; 7] = Default::default();
    let (mut tracked, mut rows, mut episodes) = (0usize, 0usize, 0usize);
    let load_before = load_average();
    for k in 0..WARM_UP_STEPS + steps {
        let keep = k >= WARM_UP_STEPS;
        let (odom, now_ns) = (sim.odom(), sim.now_ns());
        let [
            perception,
            prediction,
            decision_onnx,
            decision_orca,
            actuation,
            chain,
            allocator,
        ] = &mut samples;
        let scan = sim.scan();
        let (decision, in_allocator) = chain.time(keep, || {
            perception.time(keep, || stack.perceive(scan, &odom));
            prediction.time(keep, || stack.predict().unwrap());
            decision_onnx.time(keep, || {
                allocator_time_during(|| onnx.step(now_ns, &stack.predictions, &odom))
            })
        });
        if keep {
            allocator.wall_us.push(in_allocator.as_secs_f64() * 1e6);
            allocator.cpu_us.push(f64::NAN);
        }
        anyhow::ensure!(
            decision.policy_ok == 1,
            "the ONNX policy failed at step {k}"
        );
        decision_orca.time(keep, || {
            stack.decide(now_ns, &odom);
        });
        for _ in 0..sim.ticks_per_step() {
            let odom = sim.odom();
            let cmd = actuation.time(keep, || stack.control(sim.now_ns(), &odom));
            sim.drive(&cmd);
        }
        if keep {
            tracked += stack.tracks.count as usize;
            rows += decision.people as usize;
        }
        if sim.finish_step().is_some() {
            episodes += usize::from(keep);
            start_episode(&mut stack, &mut sim);
            onnx.command(&sim.goal_command(), &sim.odom());
        }
    }
    println!(
        "{steps} steps after {WARM_UP_STEPS} of warm-up, {episodes} episodes ended; per step \
         {:.1} people tracked, {:.1} in the policy's observation (of the world's 20)",
        tracked as f64 / steps as f64,
        rows as f64 / steps as f64
    );
    println!(
        "load average (1, 5, 15 min): before {load_before}, after {}",
        load_average()
    );
    println!();
    println!(
        "| stage | wall p50 (us) | wall p99 (us) | wall p99.99 (us) | wall max (us) | CPU p50 (us) | CPU p99 (us) | CPU p99.99 (us) | CPU max (us) | calls |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    for (s, name) in samples.iter_mut().zip(names) {
        println!("{}", s.row(name));
    }
    Ok(())
}
