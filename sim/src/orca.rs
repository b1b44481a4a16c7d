//! ORCA for one agent, computed the way RVO2 2.0 computes it (van den Berg, Guy, Lin and Manocha,
//! "Reciprocal n-body collision avoidance", 2011), in single precision like the library.
//!
//! CrowdNav asks a private RVO2 simulator for *agent 0's* new velocity only (sonic-reference A.9), and
//! agent 0's result in one `doStep` depends only on the pre-step state, so this module computes just
//! that: the neighbour search, the ORCA half-planes and RVO2's three linear programs. Obstacles are not
//! used anywhere in SoNIC and are left out. The arithmetic follows RVO2's operation order (division by
//! a scalar is a multiplication by its inverse, `RVO_EPSILON` = 1e-5) so that trajectories match the
//! reference to float rounding; `tests/golden.rs` replays the reference's own trajectories.

use std::ops::{Add, Mul, Neg, Sub};

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

use crate::Body;
use crate::config::{ConfigError, check_range};

/// RVO2's `RVO_EPSILON`.
const EPSILON: f32 = 1e-5;

/// Most neighbours one computation considers (the ORCA robot baseline sees 20 humans x 6 time slices).
pub const MAX_NEIGHBOURS: usize = 128;

/// A 2D vector with RVO2's `Vector2` semantics (single precision).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct V2 {
    x: f32,
    y: f32,
}

impl V2 {
    const fn new(x: f32, y: f32) -> Self {
        Self { x, y }
    }
    fn dot(self, o: V2) -> f32 {
        self.x * o.x + self.y * o.y
    }
    fn abs_sq(self) -> f32 {
        self.dot(self)
    }
    fn abs(self) -> f32 {
        self.abs_sq().sqrt()
    }
    /// RVO2's `operator/`: multiplies by the inverse.
    fn div(self, s: f32) -> V2 {
        let inv = 1.0 / s;
        V2::new(self.x * inv, self.y * inv)
    }
    fn normalize(self) -> V2 {
        self.div(self.abs())
    }
}

/// RVO2's `det`: the 2D cross product.
fn det(a: V2, b: V2) -> f32 {
    a.x * b.y - a.y * b.x
}

impl Add for V2 {
    type Output = V2;
    fn add(self, o: V2) -> V2 {
        V2::new(self.x + o.x, self.y + o.y)
    }
}
impl Sub for V2 {
    type Output = V2;
    fn sub(self, o: V2) -> V2 {
        V2::new(self.x - o.x, self.y - o.y)
    }
}
impl Neg for V2 {
    type Output = V2;
    fn neg(self) -> V2 {
        V2::new(-self.x, -self.y)
    }
}
impl Mul<V2> for f32 {
    type Output = V2;
    fn mul(self, v: V2) -> V2 {
        V2::new(self * v.x, self * v.y)
    }
}

/// The agent whose new velocity is computed (RVO2's agent 0).
#[derive(Clone, Copy, Debug)]
struct Ego {
    /// Position.
    pos: V2,
    /// Current velocity.
    vel: V2,
    /// Preferred velocity.
    pref_vel: V2,
    /// Radius as given to RVO2 (CrowdNav adds 0.01 + safety space).
    radius: f32,
    /// Maximum speed.
    max_speed: f32,
    /// Neighbours farther than this (centre to centre) are ignored.
    neighbor_dist: f32,
    /// At most this many nearest neighbours are considered.
    max_neighbors: usize,
    /// ORCA time horizon.
    time_horizon: f32,
}

/// Another agent as the ego sees it.
#[derive(Clone, Copy, Debug, Default)]
struct Other {
    /// Position.
    pos: V2,
    /// Velocity.
    vel: V2,
    /// Radius as given to RVO2.
    radius: f32,
}

#[derive(Clone, Copy, Debug, Default)]
struct Line {
    point: V2,
    direction: V2,
}

/// How CrowdNav drives RVO2 for a human or the ORCA robot (sonic-reference A.9).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OrcaConfig {
    /// ORCA time horizon (RVO2 `timeHorizon`).
    pub time_horizon_s: f64,
    /// Added to every radius, on top of CrowdNav's 0.01 m.
    pub safety_space_m: f64,
    /// Each human draws its neighbour distance from U(min, max) when it is created.
    pub neighbor_dist_min_m: f64,
    /// Upper end of that range.
    pub neighbor_dist_max_m: f64,
}

impl Default for OrcaConfig {
    fn default() -> Self {
        Self {
            time_horizon_s: 5.0,
            safety_space_m: 0.15,
            neighbor_dist_min_m: 5.0,
            neighbor_dist_max_m: 10.0,
        }
    }
}

impl OrcaConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        check_range("orca.time_horizon_s", self.time_horizon_s, 0.01, 100.0)?;
        check_range("orca.safety_space_m", self.safety_space_m, 0.0, 2.0)?;
        check_range(
            "orca.neighbor_dist_min_m",
            self.neighbor_dist_min_m,
            0.0,
            100.0,
        )?;
        check_range(
            "orca.neighbor_dist_max_m",
            self.neighbor_dist_max_m,
            self.neighbor_dist_min_m,
            100.0,
        )
    }
}

/// One ORCA decision as CrowdNav asks for it: the agent deciding, with its goal and speeds.
#[derive(Clone, Copy, Debug)]
pub struct Decider {
    /// The deciding agent.
    pub body: Body,
    /// Where it walks to.
    pub goal: Vector2<f64>,
    /// Speed of its preferred velocity when farther than 1 m from the goal (CrowdNav: 1 m/s).
    pub pref_speed_mps: f64,
    /// Its maximum speed (RVO2 `maxSpeed`; CrowdNav: v_pref).
    pub max_speed_mps: f64,
    /// Its neighbour distance.
    pub neighbor_dist_m: f64,
}

#[derive(Clone, Debug, Default)]
struct Scratch {
    neighbours: heapless::Vec<(f32, usize), MAX_NEIGHBOURS>,
    lines: heapless::Vec<Line, MAX_NEIGHBOURS>,
    projected: heapless::Vec<Line, MAX_NEIGHBOURS>,
}

/// Reusable scratch space for ORCA decisions: fixed capacity, no allocation per call.
#[derive(Clone, Debug, Default)]
pub struct Orca {
    scratch: Scratch,
    others: heapless::Vec<Other, MAX_NEIGHBOURS>,
}

impl Orca {
    /// New scratch space.
    pub fn new() -> Self {
        Self::default()
    }

    /// The velocity CrowdNav's ORCA policy returns for `me` among `others` (sonic-reference A.9): a
    /// private RVO2 simulator with `me` as agent 0 (radius + 0.01 + safety space, max speed v_pref)
    /// and the others with the same radius padding, `maxNeighbors` = their count, preferred velocity
    /// towards the goal (unit length beyond 1 m, the raw offset within it, times `pref_speed_mps`).
    /// Others beyond [`MAX_NEIGHBOURS`] are dropped.
    pub fn crowdnav_velocity(
        &mut self,
        me: &Decider,
        others: impl IntoIterator<Item = Body>,
        cfg: &OrcaConfig,
        dt_s: f64,
    ) -> Vector2<f64> {
        let pad = 0.01 + cfg.safety_space_m;
        self.others.clear();
        for o in others {
            if self
                .others
                .push(Other {
                    pos: to_v2(o.pos),
                    vel: to_v2(o.vel),
                    radius: (o.radius_m + pad) as f32,
                })
                .is_err()
            {
                break;
            }
        }
        let to_goal = me.goal - me.body.pos;
        let dist = to_goal.norm();
        let pref = if dist > 1.0 { to_goal / dist } else { to_goal } * me.pref_speed_mps;
        let ego = Ego {
            pos: to_v2(me.body.pos),
            vel: to_v2(me.body.vel),
            pref_vel: to_v2(pref),
            radius: (me.body.radius_m + pad) as f32,
            max_speed: me.max_speed_mps as f32,
            neighbor_dist: me.neighbor_dist_m as f32,
            max_neighbors: self.others.len(),
            time_horizon: cfg.time_horizon_s as f32,
        };
        let v = self.scratch.new_velocity(&ego, &self.others, dt_s as f32);
        Vector2::new(f64::from(v.x), f64::from(v.y))
    }
}

fn to_v2(v: Vector2<f64>) -> V2 {
    V2::new(v.x as f32, v.y as f32)
}

impl Scratch {
    /// The ego's new velocity after one RVO2 step of length `time_step` (RVO2 `Agent::computeNeighbors`
    /// followed by `Agent::computeNewVelocity`). `max_neighbors` is clamped to [`MAX_NEIGHBOURS`].
    fn new_velocity(&mut self, ego: &Ego, others: &[Other], time_step: f32) -> V2 {
        self.find_neighbours(ego, others);
        self.lines.clear();
        let inv_time_horizon = 1.0 / ego.time_horizon;
        for &(_, j) in &self.neighbours {
            let other = &others[j];
            let relative_position = other.pos - ego.pos;
            let relative_velocity = ego.vel - other.vel;
            let dist_sq = relative_position.abs_sq();
            let combined_radius = ego.radius + other.radius;
            let combined_radius_sq = combined_radius * combined_radius;
            let (direction, u);
            if dist_sq > combined_radius_sq {
                // No collision: the velocity obstacle is a truncated cone.
                let w = relative_velocity - inv_time_horizon * relative_position;
                let w_length_sq = w.abs_sq();
                let dot1 = w.dot(relative_position);
                if dot1 < 0.0 && dot1 * dot1 > combined_radius_sq * w_length_sq {
                    // Project on the cut-off circle.
                    let w_length = w_length_sq.sqrt();
                    let unit_w = w.div(w_length);
                    direction = V2::new(unit_w.y, -unit_w.x);
                    u = (combined_radius * inv_time_horizon - w_length) * unit_w;
                } else {
                    // Project on a leg of the cone.
                    let leg = (dist_sq - combined_radius_sq).sqrt();
                    let rp = relative_position;
                    direction = if det(rp, w) > 0.0 {
                        V2::new(
                            rp.x * leg - rp.y * combined_radius,
                            rp.x * combined_radius + rp.y * leg,
                        )
                        .div(dist_sq)
                    } else {
                        -V2::new(
                            rp.x * leg + rp.y * combined_radius,
                            -rp.x * combined_radius + rp.y * leg,
                        )
                        .div(dist_sq)
                    };
                    let dot2 = relative_velocity.dot(direction);
                    u = dot2 * direction - relative_velocity;
                }
            } else {
                // Already overlapping: resolve within one time step.
                let inv_time_step = 1.0 / time_step;
                let w = relative_velocity - inv_time_step * relative_position;
                let w_length = w.abs();
                let unit_w = w.div(w_length);
                direction = V2::new(unit_w.y, -unit_w.x);
                u = (combined_radius * inv_time_step - w_length) * unit_w;
            }
            let point = ego.vel + 0.5 * u;
            // Capacity equals the neighbour capacity, so this never fails.
            let _ = self.lines.push(Line { point, direction });
        }
        let mut result = V2::default();
        let fail = linear_program2(&self.lines, ego.max_speed, ego.pref_vel, false, &mut result);
        if fail < self.lines.len() {
            linear_program3(
                &self.lines,
                &mut self.projected,
                fail,
                ego.max_speed,
                &mut result,
            );
        }
        result
    }

    /// RVO2's neighbour set: centre distance squared below `neighbor_dist^2`, the nearest
    /// `max_neighbors`, sorted by distance (insertion as in `Agent::insertAgentNeighbor`, so the
    /// search radius shrinks once the list is full).
    fn find_neighbours(&mut self, ego: &Ego, others: &[Other]) {
        self.neighbours.clear();
        let max = ego.max_neighbors.min(MAX_NEIGHBOURS);
        if max == 0 {
            return;
        }
        let mut range_sq = ego.neighbor_dist * ego.neighbor_dist;
        for (j, other) in others.iter().enumerate() {
            let dist_sq = (ego.pos - other.pos).abs_sq();
            if dist_sq >= range_sq {
                continue;
            }
            if self.neighbours.len() < max {
                let _ = self.neighbours.push((dist_sq, j));
            }
            let mut i = self.neighbours.len() - 1;
            while i != 0 && dist_sq < self.neighbours[i - 1].0 {
                self.neighbours[i] = self.neighbours[i - 1];
                i -= 1;
            }
            self.neighbours[i] = (dist_sq, j);
            if self.neighbours.len() == max {
                range_sq = self.neighbours[max - 1].0;
            }
        }
    }
}

/// RVO2 `linearProgram1`: optimise on line `line_no` subject to the lines before it and the speed
/// circle. Returns false when infeasible.
fn linear_program1(
    lines: &[Line],
    line_no: usize,
    radius: f32,
    opt: V2,
    direction_opt: bool,
    result: &mut V2,
) -> bool {
    let line = lines[line_no];
    let dot = line.point.dot(line.direction);
    let discriminant = dot * dot + radius * radius - line.point.abs_sq();
    if discriminant < 0.0 {
        // The speed circle fully invalidates this line.
        return false;
    }
    let sqrt_disc = discriminant.sqrt();
    let mut t_left = -dot - sqrt_disc;
    let mut t_right = -dot + sqrt_disc;
    for other in &lines[..line_no] {
        let denominator = det(line.direction, other.direction);
        let numerator = det(other.direction, line.point - other.point);
        if denominator.abs() <= EPSILON {
            // Parallel lines.
            if numerator < 0.0 {
                return false;
            }
            continue;
        }
        let t = numerator / denominator;
        if denominator >= 0.0 {
            t_right = t_right.min(t);
        } else {
            t_left = t_left.max(t);
        }
        if t_left > t_right {
            return false;
        }
    }
    let t = if direction_opt {
        if opt.dot(line.direction) > 0.0 {
            t_right
        } else {
            t_left
        }
    } else {
        let t = line.direction.dot(opt - line.point);
        // RVO2 tests `t < tLeft` before `t > tRight`; `f32::clamp` would panic when they cross.
        if t < t_left {
            t_left
        } else if t > t_right {
            t_right
        } else {
            t
        }
    };
    *result = line.point + t * line.direction;
    true
}

/// RVO2 `linearProgram2`: the velocity closest to `opt` (or furthest along it when `direction_opt`)
/// that satisfies every line. Returns the index of the first line that fails, or `lines.len()`.
fn linear_program2(
    lines: &[Line],
    radius: f32,
    opt: V2,
    direction_opt: bool,
    result: &mut V2,
) -> usize {
    *result = if direction_opt {
        radius * opt
    } else if opt.abs_sq() > radius * radius {
        radius * opt.normalize()
    } else {
        opt
    };
    for i in 0..lines.len() {
        if det(lines[i].direction, lines[i].point - *result) > 0.0 {
            let previous = *result;
            if !linear_program1(lines, i, radius, opt, direction_opt, result) {
                *result = previous;
                return i;
            }
        }
    }
    lines.len()
}

/// RVO2 `linearProgram3`: when the program is infeasible, the velocity that minimises the largest
/// violation (no obstacle lines here, so every line may be relaxed).
fn linear_program3(
    lines: &[Line],
    projected: &mut heapless::Vec<Line, MAX_NEIGHBOURS>,
    begin: usize,
    radius: f32,
    result: &mut V2,
) {
    let mut distance = 0.0f32;
    for i in begin..lines.len() {
        if det(lines[i].direction, lines[i].point - *result) <= distance {
            continue;
        }
        projected.clear();
        for j in 0..i {
            let determinant = det(lines[i].direction, lines[j].direction);
            let point = if determinant.abs() <= EPSILON {
                if lines[i].direction.dot(lines[j].direction) > 0.0 {
                    // Same direction.
                    continue;
                }
                // Opposite direction.
                0.5 * (lines[i].point + lines[j].point)
            } else {
                lines[i].point
                    + (det(lines[j].direction, lines[i].point - lines[j].point) / determinant)
                        * lines[i].direction
            };
            let direction = (lines[j].direction - lines[i].direction).normalize();
            let _ = projected.push(Line { point, direction });
        }
        let previous = *result;
        let opt = V2::new(-lines[i].direction.y, lines[i].direction.x);
        if linear_program2(projected, radius, opt, true, result) < projected.len() {
            // Can only happen through rounding: keep the previous result.
            *result = previous;
        }
        distance = det(lines[i].direction, lines[i].point - *result);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ego(pos: V2, pref: V2) -> Ego {
        Ego {
            pos,
            vel: V2::default(),
            pref_vel: pref,
            radius: 0.46,
            max_speed: 1.0,
            neighbor_dist: 10.0,
            max_neighbors: 19,
            time_horizon: 5.0,
        }
    }

    #[test]
    fn free_agent_takes_its_preferred_velocity() {
        let mut orca = Scratch::default();
        let v = orca.new_velocity(&ego(V2::new(0.0, 0.0), V2::new(0.6, 0.0)), &[], 0.25);
        assert_eq!(v, V2::new(0.6, 0.0));
    }

    #[test]
    fn preferred_velocity_is_capped_by_max_speed() {
        let mut orca = Scratch::default();
        let v = orca.new_velocity(&ego(V2::new(0.0, 0.0), V2::new(3.0, 4.0)), &[], 0.25);
        assert!((v.abs() - 1.0).abs() < 1e-6);
    }

    #[test]
    fn neighbours_are_nearest_first_and_limited() {
        let mut orca = Scratch::default();
        let mut e = ego(V2::new(0.0, 0.0), V2::new(1.0, 0.0));
        e.max_neighbors = 2;
        let others: Vec<Other> = [5.0, 1.0, 3.0, 12.0]
            .iter()
            .map(|&x| Other {
                pos: V2::new(x, 0.0),
                vel: V2::default(),
                radius: 0.3,
            })
            .collect();
        orca.find_neighbours(&e, &others);
        let ids: Vec<usize> = orca.neighbours.iter().map(|n| n.1).collect();
        assert_eq!(ids, vec![1, 2]);
    }

    #[test]
    fn overlapping_agents_push_apart() {
        let mut orca = Scratch::default();
        let e = ego(V2::new(0.0, 0.0), V2::new(0.0, 0.0));
        let other = Other {
            pos: V2::new(0.5, 0.0),
            vel: V2::default(),
            radius: 0.46,
        };
        let v = orca.new_velocity(&e, &[other], 0.25);
        assert!(v.x < 0.0, "expected to move away, got {v:?}");
    }
}
