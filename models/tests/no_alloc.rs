//! Zero heap allocations per tick after warm-up, for the whole chain (detect, track, predict,
//! DtACI, observation), the cost and the actuator: a counting global allocator watches the ticks.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};

use nalgebra::Vector2;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sonic_models::Scan;
use sonic_models::actuation::{Actuator, ActuatorConfig, ActuatorInput, ActuatorOutput};
use sonic_models::cost::{CostConfig, CostInput, CostOutput, IntrusionCost};
use sonic_models::frames::Pose2;
use sonic_models::observation::RobotState;
use sonic_models::pipeline::{Perception, PerceptionConfig, PerceptionInput, PerceptionOutput};
use sonic_models::synthetic::{Noise, Scene, Walkers, cast};

struct Counting;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    /// Only the measuring thread counts, so the test harness's own threads do not interfere.
    static ARMED: Cell<bool> = const { Cell::new(false) };
}

fn note() {
    if ARMED.try_with(Cell::get).unwrap_or(false) {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
    }
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note();
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn chain_allocates_nothing_per_tick() {
    let mut chain = Perception::new(&PerceptionConfig::default()).unwrap();
    let mut cost = IntrusionCost::new(&CostConfig::default()).unwrap();
    let mut actuator = Actuator::new(&ActuatorConfig::default()).unwrap();
    // Outputs live on the heap from the start (they are big); creating them is construction.
    let mut out = Box::new(PerceptionOutput::default());
    let mut scan = Box::new(Scan::default());
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut walkers = Walkers::new(20, 5.0, &mut rng);
    let mut circles = heapless::Vec::new();
    let walls = [(Vector2::new(6.0, -6.0), Vector2::new(6.0, 6.0))];
    let mut cost_out = CostOutput::default();
    let mut act_out = ActuatorOutput::default();
    let mut tick =
        |k: usize, chain: &mut Perception, out: &mut PerceptionOutput, scan: &mut Scan| {
            walkers.advance(0.25);
            walkers.circles(&mut circles);
            cast(
                &Scene {
                    circles: &circles,
                    walls: &walls,
                },
                360,
                12.0,
                Noise {
                    sigma_m: 0.03,
                    dropout_prob: 0.01,
                },
                &mut rng,
                k as f64 * 0.25,
                scan,
            );
            let robot = RobotState {
                pos: Vector2::zeros(),
                vel: Vector2::new(0.3, 0.0),
                goal: Vector2::new(5.0, 0.0),
            };
            chain.step(
                &PerceptionInput {
                    scan,
                    laser_pose: Pose2::default(),
                    robot,
                },
                out,
            );
            cost.step(
                &CostInput {
                    robot_pos: robot.pos,
                    predictions: &out.predictions,
                    radii: &out.radii,
                },
                &mut cost_out,
            );
            let cmd = if k.is_multiple_of(17) {
                Vector2::new(f64::NAN, 0.0)
            } else {
                Vector2::new(0.9, -0.4)
            };
            actuator.step(
                &ActuatorInput {
                    cmd_world: cmd,
                    yaw_rad: 0.1 * k as f64,
                },
                &mut act_out,
            );
        };
    for k in 0..20 {
        tick(k, &mut chain, &mut out, &mut scan);
    }
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    ARMED.with(|a| a.set(true));
    for k in 20..420 {
        tick(k, &mut chain, &mut out, &mut scan);
    }
    ARMED.with(|a| a.set(false));
    let after = ALLOCATIONS.load(Ordering::Relaxed);
    assert!(
        out.tracks.tracks.len() >= 10,
        "the chain must be doing real work: {} tracks",
        out.tracks.tracks.len()
    );
    assert_eq!(after - before, 0, "heap allocations during 400 ticks");
}
