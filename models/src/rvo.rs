//! ORCA for one agent, computed the way RVO2 2.0 computes it (van den Berg, Guy, Lin and Manocha,
//! "Reciprocal n-body collision avoidance", 2011), in single precision like the library; and its
//! inverse, the preferred velocities that explain a velocity ORCA chose.
//!
//! CrowdNav asks a private RVO2 simulator for *agent 0's* new velocity only (reference: crowd_nav/policy/orca.py), and
//! agent 0's result in one `doStep` depends only on the pre-step state, so this module computes just
//! that: the neighbour search, the ORCA half-planes and RVO2's three linear programs. Obstacles are not
//! used anywhere in SoNIC and are left out. The arithmetic follows RVO2's operation order (division by
//! a scalar is a multiplication by its inverse, `RVO_EPSILON` = 1e-5) so that trajectories match the
//! reference to float rounding; the simulator's `tests/golden.rs` replays the reference's own
//! trajectories. The simulator's humans decide with [`Rvo::new_velocity`]; the learned predictor
//! estimates what they want with [`Rvo::preferred_arc`].

use std::ops::{Add, Mul, Neg, Sub};

use nalgebra::Vector2;

/// How close to a constraint's boundary a chosen velocity must lie for [`Rvo::preferred_arc`] to
/// call the constraint binding, m/s (RVO2 computes in single precision).
pub const BINDING_MPS: f64 = 1e-4;
/// How close to a half turn the binding constraints' normals may spread before
/// [`Rvo::preferred_arc`] gives up on the arc, rad.
const HALF_TURN_MARGIN_RAD: f64 = 1e-3;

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

#[derive(Clone, Debug, Default)]
struct Scratch {
    neighbours: heapless::Vec<(f32, usize), MAX_NEIGHBOURS>,
    lines: heapless::Vec<Line, MAX_NEIGHBOURS>,
    projected: heapless::Vec<Line, MAX_NEIGHBOURS>,
}

/// A disc as RVO2 sees it: centre, velocity and the radius given to RVO2 (padding included).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Disc {
    /// Centre.
    pub pos: Vector2<f64>,
    /// Velocity.
    pub vel: Vector2<f64>,
    /// Radius, m.
    pub radius_m: f64,
}

/// The agent deciding (RVO2's agent 0), with `maxNeighbors` = the number of others given.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Agent {
    /// Its disc and current velocity.
    pub disc: Disc,
    /// Preferred velocity.
    pub pref_vel: Vector2<f64>,
    /// RVO2 `maxSpeed`.
    pub max_speed_mps: f64,
    /// Neighbours farther than this (centre to centre) are ignored.
    pub neighbor_dist_m: f64,
    /// ORCA time horizon.
    pub time_horizon_s: f64,
}

/// Reusable scratch space for ORCA decisions: fixed capacity, no allocation per call.
#[derive(Clone, Debug, Default)]
pub struct Rvo {
    scratch: Scratch,
    others: heapless::Vec<Other, MAX_NEIGHBOURS>,
}

impl Rvo {
    /// New scratch space.
    pub fn new() -> Self {
        Self::default()
    }

    /// `agent`'s new velocity among `others` after one RVO2 step of `time_step_s`. Others beyond
    /// [`MAX_NEIGHBOURS`] are dropped.
    pub fn new_velocity(
        &mut self,
        agent: &Agent,
        others: impl IntoIterator<Item = Disc>,
        time_step_s: f64,
    ) -> Vector2<f64> {
        let ego = self.load(agent, others);
        let v = self
            .scratch
            .new_velocity(&ego, &self.others, time_step_s as f32);
        Vector2::new(f64::from(v.x), f64::from(v.y))
    }

    /// The preferred velocities of speed `pref_speed_mps` for which ORCA would have chosen `chosen`
    /// as `agent`'s new velocity among `others` (`agent.pref_vel` is not used). ORCA's velocity is
    /// the point of the feasible region (the half-planes and the speed circle) closest to the
    /// preferred one, so the preferred velocity lies on the chosen one's normal cone: `chosen` itself
    /// when no constraint binds, one point when one does, an arc when two or more do. Returns the
    /// arc's ends, counterclockwise (equal when the answer is one point), or `None` when the answer
    /// says nothing: the constraints were infeasible (RVO2's third program chose), they bind from
    /// every side or from nearly opposite sides (within [`HALF_TURN_MARGIN_RAD`] of a half turn,
    /// where rounding decides which way round the arc goes), or `chosen` is faster than `pref_speed_mps` while one binds (then each ray from
    /// it meets the circle of that speed twice). A constraint binds when `chosen` lies within
    /// [`BINDING_MPS`] of its boundary.
    pub fn preferred_arc(
        &mut self,
        agent: &Agent,
        others: impl IntoIterator<Item = Disc>,
        time_step_s: f64,
        chosen: Vector2<f64>,
        pref_speed_mps: f64,
    ) -> Option<[Vector2<f64>; 2]> {
        let ego = self.load(agent, others);
        self.scratch
            .build_lines(&ego, &self.others, time_step_s as f32);
        // Outward normals of the binding constraints.
        let mut normals: heapless::Vec<Vector2<f64>, { MAX_NEIGHBOURS + 1 }> = heapless::Vec::new();
        for l in &self.scratch.lines {
            let d = Vector2::new(f64::from(l.direction.x), f64::from(l.direction.y));
            let q = Vector2::new(f64::from(l.point.x), f64::from(l.point.y)) - chosen;
            let violation = d.x * q.y - d.y * q.x;
            if violation > BINDING_MPS {
                return None;
            }
            if violation > -BINDING_MPS {
                let _ = normals.push(Vector2::new(d.y, -d.x));
            }
        }
        let speed = chosen.norm();
        if speed > agent.max_speed_mps - BINDING_MPS && speed > 0.0 {
            let _ = normals.push(chosen / speed);
        }
        // Where the ray from `chosen` along `n` leaves the circle of the preferred speed.
        let exit = |n: &Vector2<f64>| {
            let along = chosen.dot(n);
            let disc = along * along + pref_speed_mps * pref_speed_mps - speed * speed;
            chosen + n * (disc.max(0.0).sqrt() - along).max(0.0)
        };
        if normals.is_empty() {
            return Some([chosen; 2]);
        }
        if speed > pref_speed_mps {
            // Standing still is infeasible: every ray from `chosen` meets the circle twice.
            return None;
        }
        let mean = normals.iter().sum::<Vector2<f64>>();
        match normals.len() {
            1 => Some([exit(&normals[0]); 2]),
            _ if mean.norm() < 1e-9 => None,
            _ => {
                // The cone's edges: the normals turned furthest either way from their mean.
                let turn = |n: &&Vector2<f64>| (mean.x * n.y - mean.y * n.x).atan2(mean.dot(n));
                let lo = normals.iter().min_by(|a, b| turn(a).total_cmp(&turn(b)))?;
                let hi = normals.iter().max_by(|a, b| turn(a).total_cmp(&turn(b)))?;
                // Nearly opposite edges: the mean's direction, and so the arc's, is rounding.
                if turn(&hi) - turn(&lo) > std::f64::consts::PI - HALF_TURN_MARGIN_RAD {
                    return None;
                }
                Some([exit(lo), exit(hi)])
            }
        }
    }

    /// Converts `agent` and `others` to RVO2's single precision, as the library receives them.
    fn load(&mut self, agent: &Agent, others: impl IntoIterator<Item = Disc>) -> Ego {
        self.others.clear();
        for o in others {
            let other = Other {
                pos: to_v2(o.pos),
                vel: to_v2(o.vel),
                radius: o.radius_m as f32,
            };
            if self.others.push(other).is_err() {
                break;
            }
        }
        Ego {
            pos: to_v2(agent.disc.pos),
            vel: to_v2(agent.disc.vel),
            pref_vel: to_v2(agent.pref_vel),
            radius: agent.disc.radius_m as f32,
            max_speed: agent.max_speed_mps as f32,
            neighbor_dist: agent.neighbor_dist_m as f32,
            max_neighbors: self.others.len(),
            time_horizon: agent.time_horizon_s as f32,
        }
    }
}

fn to_v2(v: Vector2<f64>) -> V2 {
    V2::new(v.x as f32, v.y as f32)
}

impl Scratch {
    /// The ego's new velocity after one RVO2 step of length `time_step` (RVO2 `Agent::computeNeighbors`
    /// followed by `Agent::computeNewVelocity`). `max_neighbors` is clamped to [`MAX_NEIGHBOURS`].
    fn new_velocity(&mut self, ego: &Ego, others: &[Other], time_step: f32) -> V2 {
        self.build_lines(ego, others, time_step);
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

    /// The ego's ORCA half-planes against its neighbours (the part of `Agent::computeNewVelocity`
    /// before the linear programs; the preferred velocity plays no part in them).
    fn build_lines(&mut self, ego: &Ego, others: &[Other], time_step: f32) {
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
    use proptest::prelude::*;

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

    fn agent(pref: Vector2<f64>, max_speed_mps: f64) -> Agent {
        Agent {
            disc: Disc {
                pos: Vector2::zeros(),
                vel: pref * 0.8,
                radius_m: 0.46,
            },
            pref_vel: pref,
            max_speed_mps,
            neighbor_dist_m: 10.0,
            time_horizon_s: 5.0,
        }
    }

    #[test]
    fn a_free_agent_shows_its_preferred_velocity() {
        let mut rvo = Rvo::new();
        let pref = Vector2::new(0.6, 0.8);
        let a = agent(pref, 1.5);
        let v = rvo.new_velocity(&a, [], 0.25);
        assert_eq!(rvo.preferred_arc(&a, [], 0.25, v, 1.0), Some([v, v]));
        // Slower than its preferred speed: the speed circle binds, the direction is the answer.
        let slow = agent(pref, 0.7);
        let v = rvo.new_velocity(&slow, [], 0.25);
        let [p, q] = rvo.preferred_arc(&slow, [], 0.25, v, 1.0).unwrap();
        assert!((p - pref).norm() < 1e-6 && p == q, "{p} {q}");
    }

    proptest! {
        /// Whatever ORCA chose, the preferred velocity it chose for is within the inverse's
        /// answer: the point, or inside the arc.
        #[test]
        fn the_inverse_contains_the_preferred_velocity(
            heading in -3.1f64..3.1,
            max_speed in 0.5f64..1.5,
            people in proptest::collection::vec(
                (-4.0f64..4.0, -4.0f64..4.0, -1.0f64..1.0, -1.0f64..1.0, 0.46f64..0.66),
                0..8,
            ),
        ) {
            let pref = Vector2::new(heading.cos(), heading.sin());
            let a = agent(pref, max_speed);
            let others: Vec<Disc> = people
                .iter()
                .map(|&(x, y, vx, vy, r)| Disc {
                    pos: Vector2::new(x, y),
                    vel: Vector2::new(vx, vy),
                    radius_m: r,
                })
                .filter(|d| d.pos.norm() > 1.2)
                .collect();
            let mut rvo = Rvo::new();
            let v = rvo.new_velocity(&a, others.iter().copied(), 0.25);
            if let Some([p, q]) = rvo.preferred_arc(&a, others.iter().copied(), 0.25, v, 1.0) {
                let turn = |from: Vector2<f64>, to: Vector2<f64>| {
                    (from.x * to.y - from.y * to.x).atan2(from.dot(&to))
                };
                if p == q {
                    // Or ORCA kept the preferred velocity, which happened to lie within
                    // BINDING_MPS of a constraint's boundary: the inverse takes the constraint
                    // as binding and answers where the preferred velocity would have been.
                    prop_assert!((p - pref).norm() < 1e-3 || (v - pref).norm() < 1e-3,
                        "exact {p} for {pref}");
                } else {
                    // Counterclockwise from p to q, through pref.
                    let span = turn(p, q).rem_euclid(std::f64::consts::TAU);
                    let at = turn(p, pref).rem_euclid(std::f64::consts::TAU);
                    prop_assert!(at <= span + 1e-3 || at > std::f64::consts::TAU - 1e-3,
                        "{pref} outside the arc {p} .. {q}");
                }
            }
        }
    }
}
