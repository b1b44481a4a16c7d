//! The MPC planner (`mpc`): a sampling model-predictive planner over a crowd's future. A
//! candidate plan holds one velocity for a few steps, then heads straight for the goal at full
//! speed. Plans that collide within the horizon are ruled out (or, when all do, the latest
//! collision wins); among the rest the plan with the earliest estimated arrival wins, each step
//! that intrudes on a person's next 1.25 s (the ITR event of the paper's appendix, with a wider
//! reach) costing `DANGER_STEPS` steps of arrival time.
//!
//! [`plan_constant_velocity`] plans on what a robot knows: each person walking on at its current
//! (predicted) velocity. The simulator's privileged teacher (`sonic_sim::oracle`) scores the same
//! plans on the crowd's true future.

use std::f64::consts::TAU;
use std::ops::Index;

use nalgebra::Vector2;

use crate::Body;

/// Steps the planner looks ahead (2.5 s).
pub const HORIZON: usize = 10;
/// The danger window: a step intrudes when the robot is closer than `DANGER_DIST_PAD` plus its
/// radius to a person's position in any of the next `DANGER_WINDOW` steps (the ITR event of the
/// paper's appendix, whose window this is).
pub const DANGER_WINDOW: usize = 5;
/// The person's reach in the danger test. The ITR metric scores 0.3 m whatever the radius (as the
/// reference does); the planner keeps 0.2 m more, because the people it plans around need not
/// walk on as predicted. On the validation seeds (100-101, 2 x 250 episodes) the wider reach
/// raised the planner's SR from 94.6 to 97.4 % at 1 m/s and from 85.4 to 88.0 % at 0.7 m/s;
/// 0.4 m and 0.6 m did less.
const DANGER_DIST_PAD: f64 = 0.5;
/// Arrival steps one danger step costs.
const DANGER_STEPS: f64 = 6.0;
/// Safety margin added to the collision distance, and checked at mid-step too (the world only
/// tests collisions at whole steps, where a fast pair can already have crossed).
pub const COLLISION_MARGIN_M: f64 = 0.05;
/// Headings of the candidate velocities.
pub const HEADINGS: usize = 24;
/// Candidate speeds, as fractions of the robot's maximum speed.
pub const SPEEDS: [f64; 4] = [0.25, 0.5, 0.75, 1.0];
/// Steps a candidate holds its velocity before heading for the goal.
pub const HOLDS: [usize; 3] = [1, 3, HORIZON];
/// Arrival steps by which a planner prefers a given velocity (the ORCA robot's) where it is safe.
pub const PREFERENCE_STEPS: f64 = 2.0;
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
pub type Crowd = heapless::Vec<(Vector2<f64>, f64), MAX_PEOPLE>;
/// Steps of a crowd future: the current one and HORIZON + DANGER_WINDOW ahead.
pub const FUTURE_STEPS: usize = HORIZON + DANGER_WINDOW + 1;

/// The robot as the planner sees it, and the decision period.
#[derive(Clone, Copy, Debug)]
pub struct Ego {
    /// Position (world frame).
    pub pos: Vector2<f64>,
    /// Current velocity.
    pub vel: Vector2<f64>,
    /// Goal.
    pub goal: Vector2<f64>,
    /// Radius.
    pub radius_m: f64,
    /// Maximum speed.
    pub max_speed_mps: f64,
    /// Decision period.
    pub dt_s: f64,
}

/// One candidate plan: a velocity held for `hold` steps, then straight to the goal.
#[derive(Clone, Copy, Debug)]
pub struct Plan {
    vel: Vector2<f64>,
    hold: usize,
}

/// The candidate plans for a robot of maximum speed `max_speed`: standing still, then every
/// heading and speed held for each of `HOLDS`.
pub fn candidates(max_speed: f64) -> impl Iterator<Item = Plan> {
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
/// `PREFERENCE_STEPS` steps slower to arrive; a change of velocity costs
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
        preferred.map(|v| (v, PREFERENCE_STEPS)),
        COMMITMENT_STEPS,
    )
    .collect();
    let first_velocity = |plan: Plan| plan_velocity(plan, 0, ego.pos, ego);
    let Some((score, plan)) = lowest(ranked.iter()) else {
        return [Vector2::zeros(); 2];
    };
    let first = first_velocity(plan);
    let far = SECOND_CHOICE_CHANGE * ego.max_speed_mps;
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
pub fn scored<'a>(
    ego: &'a Ego,
    crowd: &'a impl Index<usize, Output = Crowd>,
    preferred: Option<(Vector2<f64>, f64)>,
    commitment: f64,
) -> impl Iterator<Item = (f64, Plan)> + 'a {
    let change = move |plan: Plan| commitment * (plan.vel - ego.vel).norm() / ego.max_speed_mps;
    let preferred = preferred.into_iter().flat_map(move |(vel, steps)| {
        HOLDS.map(move |hold| {
            let plan = Plan { vel, hold };
            (score(plan, ego, crowd) - steps + change(plan), plan)
        })
    });
    preferred
        .chain(candidates(ego.max_speed_mps).map(move |p| (score(p, ego, crowd) + change(p), p)))
}

/// The robot's velocity at step `k` of `plan` from `pos`.
pub fn plan_velocity(plan: Plan, k: usize, pos: Vector2<f64>, ego: &Ego) -> Vector2<f64> {
    if k < plan.hold {
        return plan.vel;
    }
    let to_goal = ego.goal - pos;
    let dist = to_goal.norm();
    if dist == 0.0 {
        return Vector2::zeros();
    }
    to_goal * (ego.max_speed_mps.min(dist / ego.dt_s) / dist)
}

/// The score of `plan` against the crowd's future (lower is better): a collision within the
/// horizon scores above every safe plan, later collisions lower; a safe plan scores its estimated
/// arrival step plus `DANGER_STEPS` per danger step.
pub fn score(plan: Plan, ego: &Ego, crowd: &impl Index<usize, Output = Crowd>) -> f64 {
    let danger_dist = ego.radius_m + DANGER_DIST_PAD;
    let mut pos = ego.pos;
    let mut danger = 0.0;
    for k in 1..=HORIZON {
        let prev = pos;
        pos += plan_velocity(plan, k - 1, pos, ego) * ego.dt_s;
        let collides = crowd[k]
            .iter()
            .zip(&crowd[k - 1])
            .any(|(&(h, hr), &(h0, _))| {
                let min = ego.radius_m + hr + COLLISION_MARGIN_M;
                // A respawned human jumps: its mid-step position means nothing.
                let mid_valid = (h - h0).norm() < 1.0;
                (pos - h).norm() < min
                    || (mid_valid && ((pos + prev) - (h + h0)).norm() < 2.0 * min)
            });
        if collides {
            return 1e6 - k as f64;
        }
        if (pos - ego.goal).norm() < ego.radius_m {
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
        + (pos - ego.goal).norm() / (ego.max_speed_mps * ego.dt_s)
        + DANGER_STEPS * danger
}

#[cfg(test)]
mod tests {
    use super::*;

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
            pos: Vector2::new(0.0, -4.0),
            vel: Vector2::new(0.1 * side, 0.5),
            goal: Vector2::new(0.0, 4.0),
            radius_m: 0.3,
            max_speed_mps: 1.0,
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
        assert!(candidates(0.7).all(|p| {
            plan_velocity(p, 0, Vector2::zeros(), &mirror_encounter(1.0).0).norm() <= 0.7 + 1e-12
        }));
    }
}
