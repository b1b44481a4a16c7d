//! The privileged teacher (`oracle`): a sampling model-predictive planner that knows the crowd's
//! true future. It is the headroom row of the results tables and the expert that labels the
//! states a learner visits (issue 10).
//!
//! Each decision clones the world and rolls it forward: with the reference's invisible robot the
//! humans ignore the robot, so one rollout serves every candidate plan; when humans can see the
//! robot, the best candidates are each rolled through a clone of their own and scored again on
//! the crowd that reacted to them. A candidate plan holds one velocity for a few steps, then heads
//! straight for the goal at full speed. Plans that collide within the horizon are ruled out (or,
//! when all do, the latest collision wins); among the rest the plan with the earliest estimated
//! arrival wins, each step that intrudes on a person's next 1.25 s (the test's danger event,
//! sonic-reference C.3) costing `DANGER_STEPS` steps of arrival time.
//!
//! What the teacher sees that a policy cannot: the other humans' intentions, including the random
//! goal changes of the next few seconds (the clone carries the world's RNG). Goal changes and
//! respawns are drawn clear of the robot's position, so the clone, whose robot stands still,
//! can differ from the real future near the robot; the cache below notices and rolls again.

use std::collections::VecDeque;
use std::f64::consts::TAU;
use std::ops::Index;

use nalgebra::Vector2;

use crate::Body;
use crate::policy::{OrcaRobot, RobotPolicy};
use crate::world::{Robot, World};

/// Steps the planner looks ahead (2.5 s).
const HORIZON: usize = 10;
/// The test's danger window: a step intrudes when the robot is closer than `DANGER_DIST_PAD` plus
/// its radius to a person's position in any of the next `DANGER_WINDOW` steps.
const DANGER_WINDOW: usize = 5;
/// The nominal human radius of the danger test (sonic-reference C.3, J.8).
const DANGER_DIST_PAD: f64 = 0.3;
/// Arrival steps one danger step costs.
const DANGER_STEPS: f64 = 6.0;
/// Safety margin added to the collision distance, and checked at mid-step too (the world only
/// tests collisions at whole steps, where a fast pair can already have crossed).
const COLLISION_MARGIN_M: f64 = 0.05;
/// Headings of the candidate velocities.
const HEADINGS: usize = 24;
/// Candidate speeds, as fractions of the robot's maximum speed.
const SPEEDS: [f64; 4] = [0.25, 0.5, 0.75, 1.0];
/// Steps a candidate holds its velocity before heading for the goal.
const HOLDS: [usize; 3] = [1, 3, HORIZON];
/// Candidates rolled through their own clone when humans see the robot.
const REACTIVE_CANDIDATES: usize = 8;
/// Arrival steps by which the teacher of [`OracleRobot::teacher`] prefers the ORCA robot's
/// velocity.
const TEACHER_ORCA_PREFERENCE_STEPS: f64 = 2.0;
/// Arrival steps the constant-velocity planner charges per maximum speed of change from the
/// robot's current velocity: near-ties go to the plan the robot is already following, so that
/// its choices (and a student's labels) do not flip between sides of a person from one step to
/// the next.
const COMMITMENT_STEPS: f64 = 0.5;

/// How far, in maximum speeds, a second choice's first velocity must be from the first choice's
/// ([`constant_velocity_choices`]): the other way round a person, not a neighbouring candidate.
const SECOND_CHOICE_CHANGE: f64 = 0.5;
/// The candidates [`scored`] yields: the preferred velocity for each hold, then [`candidates`].
const SCORED: usize = HOLDS.len() + 1 + HOLDS.len() * HEADINGS * SPEEDS.len();

/// People the planner plans around (the world's humans, or a robot's tracks).
pub const MAX_PEOPLE: usize = 64;
/// Humans' positions and radii at one future step.
type Crowd = heapless::Vec<(Vector2<f64>, f64), MAX_PEOPLE>;
/// Steps of a crowd future: the current one and HORIZON + DANGER_WINDOW ahead.
const FUTURE_STEPS: usize = HORIZON + DANGER_WINDOW + 1;

/// The robot as the planner sees it: its state (`v_pref_mps` is its maximum speed) and the
/// decision period.
#[derive(Clone, Copy, Debug)]
pub struct Ego {
    /// The robot.
    pub robot: Robot,
    /// Decision period.
    pub dt_s: f64,
}

impl Ego {
    fn of(world: &World) -> Self {
        Self {
            robot: *world.robot(),
            dt_s: world.config().dt_s,
        }
    }
}

/// One candidate plan: a velocity held for `hold` steps, then straight to the goal.
#[derive(Clone, Copy, Debug)]
struct Plan {
    vel: Vector2<f64>,
    hold: usize,
}

/// The planner. It keeps the last rollout of the crowd, so that consecutive decisions in one
/// episode extend it by one step instead of rolling it again.
#[derive(Clone, Debug, Default)]
pub struct OracleRobot {
    /// The clone at the last rolled step, the world's step count the rollout starts from, and the
    /// crowd at steps 0..=HORIZON + DANGER_WINDOW from there.
    cache: Option<(World, u32, VecDeque<Crowd>)>,
    orca: OrcaRobot,
    /// Arrival steps by which ORCA's velocity is preferred (0: not a candidate at all).
    orca_preference_steps: f64,
    /// What the planner knows of the crowd's future.
    foresight: Foresight,
}

/// What the planner knows of the crowd's future.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Foresight {
    /// The true future, rolled through a clone of the world (privileged).
    #[default]
    True,
    /// The visible humans, each walking on at its current velocity: what a policy's constant-velocity
    /// predictions tell it (no privileged information).
    ConstantVelocity,
}

fn crowd_of(world: &World) -> Crowd {
    world.humans().iter().map(|h| (h.pos, h.radius_m)).collect()
}

impl OracleRobot {
    /// The teacher for a student policy: where the ORCA robot's choice is safe on the true future
    /// and at most `TEACHER_ORCA_PREFERENCE_STEPS` steps slower to arrive, it says what ORCA says
    /// (a smoother function of what the student observes); elsewhere what the plan search found.
    /// Measured on 200 episodes of test seed 0: SR 98.5 %, CR 1.5 % against 100 % / 0 % without.
    pub fn teacher() -> Self {
        Self {
            orca_preference_steps: TEACHER_ORCA_PREFERENCE_STEPS,
            ..Self::default()
        }
    }

    /// The teacher of [`OracleRobot::teacher`] planning on the constant-velocity future of the
    /// visible humans, each as wide as the widest human (`humans.radius_max_m`), so that its labels
    /// depend only on what a student observes (positions and velocities, not radii); it keeps to
    /// the side it is taking ([`plan_constant_velocity`]). 5 x 250 episodes: SR 96.3 % in
    /// distribution (96.9 % with the true radii and 3 steps per intrusion step, but a student
    /// cloning that teacher collided more than twice as often: docs/training.md).
    pub fn constant_velocity_teacher() -> Self {
        Self {
            foresight: Foresight::ConstantVelocity,
            ..Self::teacher()
        }
    }

    /// Caches the crowd's future from `world`'s current state, steps 0..=HORIZON + DANGER_WINDOW,
    /// with the robot standing still (the humans cannot see it): shifted by one step when the
    /// world took the step the rollout foresaw, rolled again otherwise.
    fn crowd_future(&mut self, world: &World) {
        let now = crowd_of(world);
        match self.cache.as_mut() {
            Some((_, base, crowd)) if *base == world.steps() && crowd[0] == now => {}
            Some((clone, base, crowd)) if *base + 1 == world.steps() && crowd[1] == now => {
                crowd.pop_front();
                clone.step(Vector2::zeros());
                crowd.push_back(crowd_of(clone));
                *base += 1;
            }
            _ => {
                let mut clone = world.without_futures();
                let crowd = rollout(&mut clone, |_| Vector2::zeros());
                self.cache = Some((clone, world.steps(), crowd));
            }
        }
    }
}

/// The candidate plans for a robot of maximum speed `max_speed`: standing still, then every
/// heading and speed held for each of `HOLDS`.
fn candidates(max_speed: f64) -> impl Iterator<Item = Plan> {
    let stop = Plan {
        vel: Vector2::zeros(),
        hold: HORIZON,
    };
    let moves = HOLDS.into_iter().flat_map(move |hold| {
        (0..HEADINGS).flat_map(move |k| {
            let a = TAU * k as f64 / HEADINGS as f64;
            SPEEDS.map(|s| Plan {
                vel: Vector2::new(a.cos(), a.sin()) * (s * max_speed),
                hold,
            })
        })
    });
    std::iter::once(stop).chain(moves)
}

/// `people` at steps 0..=HORIZON + DANGER_WINDOW, each at its current velocity (the first
/// `MAX_PEOPLE`).
fn constant_velocity_future(
    people: impl Iterator<Item = Body> + Clone,
    dt_s: f64,
) -> heapless::Vec<Crowd, FUTURE_STEPS> {
    (0..FUTURE_STEPS)
        .map(|k| {
            people
                .clone()
                .take(MAX_PEOPLE)
                .map(|b| (b.pos + b.vel * (k as f64 * dt_s), b.radius_m))
                .collect()
        })
        .collect()
}

/// The constant-velocity planner (no privileged information, no allocation): the best first
/// velocity for `ego` among the candidate plans, every person in `people` walking on at its
/// current velocity. `preferred` (ORCA's velocity, say) wins where it is safe and at most
/// `TEACHER_ORCA_PREFERENCE_STEPS` steps slower to arrive; a change of velocity costs
/// `COMMITMENT_STEPS` per maximum speed.
pub fn plan_constant_velocity(
    ego: &Ego,
    people: impl Iterator<Item = Body> + Clone,
    preferred: Option<Vector2<f64>>,
) -> Vector2<f64> {
    constant_velocity_choices(ego, people, preferred, 0.0)[0]
}

/// [`plan_constant_velocity`]'s choice and its second choice: the best plan whose first velocity
/// is at least `SECOND_CHOICE_CHANGE` maximum speeds away from the first choice's and which scores
/// at most `margin_steps` arrival steps worse (the first choice again when no plan does). Where
/// two ways round a person score alike, a student may take either (the trainer's imitation loss
/// counts the nearer one), instead of being pulled to their average, the straight line between.
pub fn constant_velocity_choices(
    ego: &Ego,
    people: impl Iterator<Item = Body> + Clone,
    preferred: Option<Vector2<f64>>,
    margin_steps: f64,
) -> [Vector2<f64>; 2] {
    let crowd = constant_velocity_future(people, ego.dt_s);
    let ranked: heapless::Vec<(f64, Plan), SCORED> = scored(
        ego,
        &crowd,
        preferred.map(|v| (v, TEACHER_ORCA_PREFERENCE_STEPS)),
        COMMITMENT_STEPS,
    )
    .collect();
    let first_velocity = |plan: Plan| plan_velocity(plan, 0, ego.robot.pos, ego);
    let Some((score, plan)) = lowest(ranked.iter()) else {
        return [Vector2::zeros(); 2];
    };
    let first = first_velocity(plan);
    let far = SECOND_CHOICE_CHANGE * ego.robot.v_pref_mps;
    let second =
        lowest(ranked.iter().filter(|&&(s, p)| {
            s <= score + margin_steps && (first_velocity(p) - first).norm() >= far
        }))
        .map_or(first, |(_, p)| first_velocity(p));
    [first, second]
}

/// The plan of lowest score (the first of equals).
fn lowest<'a>(plans: impl Iterator<Item = &'a (f64, Plan)>) -> Option<(f64, Plan)> {
    plans.copied().min_by(|a, b| a.0.total_cmp(&b.0))
}

/// Every candidate plan with its score against `crowd`, in a fixed order: the preferred velocity
/// held for each of `HOLDS` (its score lowered by the preference), then [`candidates`]; each
/// score raised by `commitment` steps per maximum speed of change from the current velocity.
fn scored<'a>(
    ego: &'a Ego,
    crowd: &'a impl Index<usize, Output = Crowd>,
    preferred: Option<(Vector2<f64>, f64)>,
    commitment: f64,
) -> impl Iterator<Item = (f64, Plan)> + 'a {
    let change =
        move |plan: Plan| commitment * (plan.vel - ego.robot.vel).norm() / ego.robot.v_pref_mps;
    let preferred = preferred.into_iter().flat_map(move |(vel, steps)| {
        HOLDS.map(move |hold| {
            let plan = Plan { vel, hold };
            (score(plan, ego, crowd) - steps + change(plan), plan)
        })
    });
    preferred
        .chain(candidates(ego.robot.v_pref_mps).map(move |p| (score(p, ego, crowd) + change(p), p)))
}

/// Steps `clone` HORIZON + DANGER_WINDOW times with the robot action `action(k)` at step k, and
/// returns the crowd at every step from the current one.
fn rollout(clone: &mut World, action: impl Fn(usize) -> Vector2<f64>) -> VecDeque<Crowd> {
    let mut crowd = VecDeque::with_capacity(FUTURE_STEPS);
    crowd.push_back(crowd_of(clone));
    for k in 0..HORIZON + DANGER_WINDOW {
        clone.step(action(k));
        crowd.push_back(crowd_of(clone));
    }
    crowd
}

/// The robot's velocity at step `k` of `plan` from `pos`.
fn plan_velocity(plan: Plan, k: usize, pos: Vector2<f64>, ego: &Ego) -> Vector2<f64> {
    if k < plan.hold {
        return plan.vel;
    }
    let to_goal = ego.robot.goal - pos;
    let dist = to_goal.norm();
    if dist == 0.0 {
        return Vector2::zeros();
    }
    to_goal * (ego.robot.v_pref_mps.min(dist / ego.dt_s) / dist)
}

/// The score of `plan` against the crowd's future (lower is better): a collision within the
/// horizon scores above every safe plan, later collisions lower; a safe plan scores its estimated
/// arrival step plus `DANGER_STEPS` per danger step.
fn score(plan: Plan, ego: &Ego, crowd: &impl Index<usize, Output = Crowd>) -> f64 {
    let danger_dist = ego.robot.radius_m + DANGER_DIST_PAD;
    let mut pos = ego.robot.pos;
    let mut danger = 0.0;
    for k in 1..=HORIZON {
        let prev = pos;
        pos += plan_velocity(plan, k - 1, pos, ego) * ego.dt_s;
        let collides = crowd[k]
            .iter()
            .zip(&crowd[k - 1])
            .any(|(&(h, hr), &(h0, _))| {
                let min = ego.robot.radius_m + hr + COLLISION_MARGIN_M;
                // A respawned human jumps: its mid-step position means nothing.
                let mid_valid = (h - h0).norm() < 1.0;
                (pos - h).norm() < min
                    || (mid_valid && ((pos + prev) - (h + h0)).norm() < 2.0 * min)
            });
        if collides {
            return 1e6 - k as f64;
        }
        if (pos - ego.robot.goal).norm() < ego.robot.radius_m {
            return k as f64 + DANGER_STEPS * danger;
        }
        let intrudes = (k + 1..=k + DANGER_WINDOW).any(|m| {
            crowd[m]
                .iter()
                .any(|&(h, _)| (pos - h).norm() < danger_dist)
        });
        if intrudes {
            danger += 1.0;
        }
    }
    HORIZON as f64
        + (pos - ego.robot.goal).norm() / (ego.robot.v_pref_mps * ego.dt_s)
        + DANGER_STEPS * danger
}

impl RobotPolicy for OracleRobot {
    /// The constant-velocity teacher's [`constant_velocity_choices`]; the privileged planners'
    /// only choice, twice.
    fn choices(&mut self, world: &World, margin_steps: f64) -> [Vector2<f64>; 2] {
        if self.foresight != Foresight::ConstantVelocity {
            return [self.act(world); 2];
        }
        let preferred = (self.orca_preference_steps > 0.0).then(|| self.orca.act(world));
        // Every person as wide as the widest: a student does not observe radii.
        let radius_m = world.config().humans.radius_max_m;
        let visible = world
            .humans()
            .iter()
            .filter(|h| h.visible)
            .map(move |h| Body {
                radius_m,
                ..h.body()
            });
        constant_velocity_choices(&Ego::of(world), visible, preferred, margin_steps)
    }

    fn name(&self) -> String {
        match (self.foresight, self.orca_preference_steps > 0.0) {
            (Foresight::True, false) => "oracle",
            (Foresight::True, true) => "teacher",
            (Foresight::ConstantVelocity, _) => "cv-teacher",
        }
        .into()
    }

    fn reset(&mut self) {
        self.cache = None;
    }

    fn act(&mut self, world: &World) -> Vector2<f64> {
        if self.foresight == Foresight::ConstantVelocity {
            return self.choices(world, 0.0)[0];
        }
        let ego = Ego::of(world);
        let preferred = (self.orca_preference_steps > 0.0)
            .then(|| (self.orca.act(world), self.orca_preference_steps));
        self.crowd_future(world);
        let Some((_, _, crowd)) = &self.cache else {
            return Vector2::zeros();
        };
        let mut ranked: Vec<(f64, Plan)> = scored(&ego, crowd, preferred, 0.0).collect();
        // Stable sort: ties keep the candidate order, so the choice is deterministic.
        ranked.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut best = ranked.first().copied();
        if world.config().visible_robot {
            // Humans react to the robot: score the best plans on the crowd that reacts to each.
            best = ranked
                .iter()
                .take(REACTIVE_CANDIDATES)
                .map(|&(_, plan)| {
                    let mut clone = world.without_futures();
                    let path = robot_path(plan, &ego);
                    let crowd = rollout(&mut clone, |k| {
                        path.get(k).copied().unwrap_or_else(Vector2::zeros)
                    });
                    (score(plan, &ego, &crowd), plan)
                })
                .min_by(|a, b| a.0.total_cmp(&b.0));
        }
        best.map_or_else(Vector2::zeros, |(_, plan)| {
            plan_velocity(plan, 0, ego.robot.pos, &ego)
        })
    }
}

/// The velocities `plan` applies at steps 0..HORIZON from `ego`'s position.
fn robot_path(plan: Plan, ego: &Ego) -> Vec<Vector2<f64>> {
    let mut pos = ego.robot.pos;
    (0..HORIZON)
        .map(|k| {
            let v = plan_velocity(plan, k, pos, ego);
            pos += v * ego.dt_s;
            v
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::{Event, Human, WorldConfig};

    fn human(pos: Vector2<f64>, goal: Vector2<f64>) -> Human {
        Human {
            person_id: 0,
            pos,
            vel: Vector2::zeros(),
            goal,
            radius_m: 0.4,
            v_pref_mps: 1.0,
            pref_speed_mps: 1.0,
            neighbor_dist_m: 10.0,
            visible: true,
            walked_m: 0.0,
        }
    }

    /// Runs `policy` from a hand-built head-on encounter: the robot at (0, -4) heading for (0, 4),
    /// a person walking the same line the other way. Returns the final event and the smallest
    /// surface gap.
    fn head_on(policy: &mut dyn RobotPolicy, visible_robot: bool) -> (Event, f64) {
        let cfg = WorldConfig {
            visible_robot,
            ..WorldConfig::default()
        };
        let mut world = World::new(&cfg).unwrap();
        let robot = Robot {
            pos: Vector2::new(0.0, -4.0),
            vel: Vector2::zeros(),
            goal: Vector2::new(0.0, 4.0),
            ..*world.robot()
        };
        let person = human(Vector2::new(0.0, 4.0), Vector2::new(0.0, -6.0));
        world.set_scene(robot, &[person]).unwrap();
        policy.reset();
        let mut gap = f64::INFINITY;
        loop {
            let r = world.robot();
            for h in world.humans() {
                gap = gap.min((r.pos - h.pos).norm() - r.radius_m - h.radius_m);
            }
            let out = world.step(policy.act(&world));
            if out.event.is_terminal() {
                return (out.event, gap);
            }
        }
    }

    #[test]
    fn the_oracle_steps_around_a_person_walking_head_on() {
        // Straight to the goal meets the person: the encounter is a real one.
        let (event, _) = head_on(&mut crate::policy::StraightRobot, false);
        assert_eq!(event, Event::Collision);
        for (name, oracle) in [
            ("planner", OracleRobot::default()),
            ("teacher", OracleRobot::teacher()),
            (
                "constant-velocity teacher",
                OracleRobot::constant_velocity_teacher(),
            ),
        ] {
            for visible in [false, true] {
                let (event, gap) = head_on(&mut oracle.clone(), visible);
                assert_eq!(event, Event::ReachGoal, "{name}, visible robot {visible}");
                assert!(
                    gap > COLLISION_MARGIN_M - 1e-9,
                    "{name}: gap {gap} m, visible robot {visible}"
                );
            }
        }
    }

    /// A person standing on the robot's straight line to its goal, the robot drifting to `side`:
    /// passing on the left and on the right are mirror images and score the same but for the
    /// change of velocity.
    fn mirror_encounter(side: f64) -> (Ego, Body) {
        let person = Body {
            pos: Vector2::new(0.0, -2.5),
            vel: Vector2::zeros(),
            radius_m: 0.4,
        };
        let ego = Ego {
            robot: Robot {
                pos: Vector2::new(0.0, -4.0),
                vel: Vector2::new(0.1 * side, 0.5),
                goal: Vector2::new(0.0, 4.0),
                radius_m: 0.3,
                v_pref_mps: 1.0,
            },
            dt_s: 0.25,
        };
        (ego, person)
    }

    #[test]
    fn the_constant_velocity_planner_keeps_to_the_side_it_is_already_taking() {
        for side in [-1.0, 1.0] {
            let (ego, person) = mirror_encounter(side);
            let v = plan_constant_velocity(&ego, std::iter::once(person), None);
            assert_eq!(v.x.signum(), side, "moving to side {side}, planned {v:?}");
        }
    }

    #[test]
    fn the_second_choice_passes_a_person_on_the_other_side() {
        // Within a margin the other way round is the second choice; without one there is none
        // (the first choice twice).
        let (ego, person) = mirror_encounter(1.0);
        let choices =
            |margin| constant_velocity_choices(&ego, std::iter::once(person), None, margin);
        let [first, second] = choices(1.0);
        assert!(first.x > 0.0 && second.x < 0.0, "{first:?} then {second:?}");
        let [first, second] = choices(0.0);
        assert_eq!(first, second);
    }

    #[test]
    fn candidates_cover_every_heading_speed_and_hold() {
        assert_eq!(
            candidates(1.0).count(),
            1 + HOLDS.len() * HEADINGS * SPEEDS.len()
        );
        let world = World::new(&WorldConfig::default()).unwrap();
        let plan = candidates(world.robot().v_pref_mps).nth(1).unwrap();
        let path = robot_path(plan, &Ego::of(&world));
        assert_eq!(path.len(), HORIZON);
        assert!(
            path.iter()
                .all(|v| v.norm() <= world.robot().v_pref_mps + 1e-12)
        );
    }
}
