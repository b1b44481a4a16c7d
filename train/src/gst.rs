//! The learned trajectory predictor of SoNIC w/ GST (issue 13): its data set, its network in burn,
//! its training and its ONNX export ([`sonic_models::gst`] runs the file).
//!
//! * Data: the simulator's humans with random parameters (in distribution, the reference's "rand"
//!   collection), the robot invisible and driving to its goal. Every step is a scene: the visible
//!   people (at most [`ROWS`]) with the histories that [`Histories`] keeps in the daemon, and for
//!   each the true positions of the next [`PRED_STEPS`] steps, relative to its current one.
//!   Train, validation and test episodes come from disjoint seed ranges.
//! * Network: per person, an MLP over its velocity history; over people, one layer of multi-head
//!   attention whose keys and values add an embedding of the pair's relative position, relative
//!   velocity and distance ([`Inputs::pair`]; the reference's spatial transformer sees positions
//!   as well); a decoder
//!   adds a correction to the constant-velocity extrapolation of the last velocity. It sees only
//!   differences of positions, so it does not learn the arena's coordinates.
//! * Loss: the average displacement error (ADE, m) over the people with a learned prediction,
//!   each scene rotated by a random angle and its speeds scaled by a random factor.

use std::f64::consts::FRAC_PI_2;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::Path;

use burn::module::Module;
use burn::nn::Linear;
use burn::tensor::activation::{relu, softmax};
use burn::tensor::{Device, Tensor, TensorData};
use nalgebra::Vector2;
use prost::Message;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use sonic_models::Scan;
use sonic_models::frames::Pose2;
use sonic_models::gst::{
    FEATURES, FEATURES_VERSION, Histories, Inputs, MODEL_KIND, OUTPUTS, PAIR_FEATURES, ROWS,
};
use sonic_models::observation::RobotState;
use sonic_models::pipeline::{Perception, PerceptionConfig, PerceptionInput, PerceptionOutput};
use sonic_models::predict::PRED_STEPS;
use sonic_models::track::TrackSet;
use sonic_sim::lidar::{LaserPose, Lidar, LidarConfig, PersonShape};
use sonic_sim::sonic_env::true_tracks;
use sonic_sim::world::{MAX_HUMANS, World, WorldConfig};
use tract_onnx::pb;

use crate::export::{ExportError, Graph, attr_int, model_proto};
use crate::net::{FlatParam, Init, MASKED_LOGIT, flatten, gradients, linear, load};
use crate::ppo::{Adam, clip_global_norm};

/// Attention heads.
pub const HEADS: usize = 4;
/// Person embedding width (sonic-reference B.2: 64).
pub const EMBED: usize = 64;
/// Pair embedding width.
pub const EDGE: usize = 16;
/// Decoder hidden width.
pub const DECODER: usize = 128;
/// Keeps the ADE's gradient finite at zero error.
const ADE_EPS: f32 = 1e-6;
/// Steps per episode of the data set (the reference's 49 s).
const EPISODE_STEPS: usize = 196;
/// Speed of the data set's robot towards its goal.
const ROBOT_SPEED_MPS: f64 = 0.6;
/// Largest distance from a track to the person whose future is its target (perception-report's
/// matching gate).
const MATCH_M: f64 = 0.5;

/// One training example: a step's visible people, padded to [`ROWS`].
#[derive(Clone, Debug, PartialEq)]
pub struct Scene {
    /// The network's inputs.
    pub inputs: Inputs,
    /// 1 where the row has a learned prediction and its whole future is known (the loss's rows).
    pub scored: [f32; ROWS],
    /// The true future, m from the current position, x then y per step.
    pub target: [[f32; OUTPUTS]; ROWS],
}

/// The data set's three splits by seed range.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Split {
    /// Training episodes.
    Train,
    /// Validation (the best epoch).
    Validation,
    /// Test (the reported figures).
    Test,
}

impl Split {
    /// File name inside the data directory.
    pub fn file(self) -> &'static str {
        match self {
            Self::Train => "train.bin",
            Self::Validation => "validation.bin",
            Self::Test => "test.bin",
        }
    }

    /// World seed of episode `k` of the split (ranges far from the policy's seeds).
    pub fn seed(self, k: u64) -> u64 {
        let base = match self {
            Self::Train => 10_000_000,
            Self::Validation => 20_000_000,
            Self::Test => 30_000_000,
        };
        base + k
    }
}

/// Where a data set's histories come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Source {
    /// The simulator's true states of the visible humans.
    Truth,
    /// The tracks of the simulated LiDAR's scans, through the daemon's detector and tracker
    /// ([`Sensing`]): the histories `sonicd` keeps.
    Tracks,
    /// Both: each episode from the true states, and every `--tracks-every`-th also from tracks.
    Both,
}

impl Source {
    fn tracks(self) -> &'static [bool] {
        match self {
            Self::Truth => &[false],
            Self::Tracks => &[true],
            Self::Both => &[false, true],
        }
    }
}

/// The simulated RPLIDAR and the daemon's perception chain (default configs, as `sonicd --sim`),
/// whose tracks stand in for the true states.
pub struct Sensing {
    lidar: Lidar,
    chain: Perception,
    shapes: heapless::Vec<PersonShape, MAX_HUMANS>,
    scan: Box<Scan>,
    out: Box<PerceptionOutput>,
    rng: ChaCha8Rng,
}

impl Sensing {
    /// The default LiDAR and chain.
    pub fn new() -> Result<Self, GstError> {
        Ok(Self {
            lidar: Lidar::new(&LidarConfig::default()).map_err(chain_err)?,
            chain: Perception::new(&PerceptionConfig::default()).map_err(chain_err)?,
            shapes: heapless::Vec::new(),
            scan: Box::default(),
            out: Box::default(),
            rng: ChaCha8Rng::seed_from_u64(0),
        })
    }

    fn reset(&mut self, seed: u64) {
        self.chain.reset(seed);
        self.rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_1da2);
    }

    /// Scans `world`, tracks, and returns the live tracks.
    fn tracks(&mut self, world: &World) -> Result<&TrackSet, GstError> {
        let robot = world.robot();
        // The laser's x axis points along the world's y axis, as in sonicd --sim.
        let pose = LaserPose {
            pos: robot.pos,
            yaw_rad: FRAC_PI_2,
        };
        world.person_shapes(&mut self.shapes);
        let (shapes, stamp) = (&self.shapes, world.time_s());
        self.lidar
            .scan(&pose, shapes, &mut self.rng, stamp, &mut self.scan);
        let input = PerceptionInput {
            scan: &self.scan,
            laser_pose: Pose2 {
                pos: pose.pos,
                yaw_rad: pose.yaw_rad,
            },
            robot: RobotState {
                pos: robot.pos,
                vel: robot.vel,
                goal: robot.goal,
            },
        };
        self.chain.step(&input, &mut self.out).map_err(chain_err)?;
        Ok(&self.out.tracks)
    }
}

fn chain_err(e: impl std::fmt::Display) -> GstError {
    GstError {
        path: "the simulated LiDAR's perception chain".into(),
        message: e.to_string(),
    }
}

/// The scenes of one episode of `world` from `seed` (see the module documentation), the
/// histories from `sensing`'s tracks when given, else from the true states. A history's target is
/// the true future of the visible person nearest its current position (itself, for true states),
/// relative to that position; a track with no person within `MATCH_M` is not scored.
pub fn episode_scenes(
    world: &mut World,
    seed: u64,
    dt_s: f64,
    mut sensing: Option<&mut Sensing>,
) -> Result<Vec<Scene>, GstError> {
    world.reset(seed);
    if let Some(s) = sensing.as_mut() {
        s.reset(seed);
    }
    let mut truth: Vec<TrackSet> = Vec::with_capacity(EPISODE_STEPS);
    let mut seen: Vec<TrackSet> = Vec::with_capacity(EPISODE_STEPS);
    for _ in 0..EPISODE_STEPS {
        let mut now = TrackSet::default();
        true_tracks(world, &mut now);
        truth.push(now);
        match sensing.as_mut() {
            Some(s) => seen.push(s.tracks(world)?.clone()),
            None => seen.push(truth[truth.len() - 1].clone()),
        }
        let r = world.robot();
        let to_goal = r.goal - r.pos;
        let action = if to_goal.norm() > ROBOT_SPEED_MPS * dt_s {
            to_goal.normalize() * ROBOT_SPEED_MPS
        } else {
            Vector2::zeros()
        };
        world.step(action);
    }
    let mut histories = Histories::default();
    let mut scenes = Vec::new();
    for t in 0..seen.len() {
        histories.update(&seen[t]);
        if t + PRED_STEPS >= seen.len() {
            continue;
        }
        let rows = histories.rows();
        let mut scene = Scene {
            inputs: Inputs::default(),
            scored: [0.0; ROWS],
            target: [[0.0; OUTPUTS]; ROWS],
        };
        scene.inputs.fill(rows);
        for (i, h) in rows.iter().take(ROWS).enumerate() {
            let person = truth[t]
                .tracks
                .iter()
                .filter(|p| p.reported)
                .map(|p| (p.id, (p.pos - h.pos).norm()))
                .filter(|&(_, d)| d < MATCH_M)
                .min_by(|a, b| a.1.total_cmp(&b.1));
            let future: Option<Vec<Vector2<f64>>> = person.and_then(|(id, _)| {
                (1..=PRED_STEPS)
                    .map(|k| {
                        truth[t + k]
                            .tracks
                            .iter()
                            .find(|p| p.id == id)
                            .map(|p| p.pos)
                    })
                    .collect()
            });
            if let Some(future) = future.filter(|_| h.valid()) {
                scene.scored[i] = 1.0;
                for (k, p) in future.iter().enumerate() {
                    let d = p - h.pos;
                    scene.target[i][2 * k] = d.x as f32;
                    scene.target[i][2 * k + 1] = d.y as f32;
                }
            }
        }
        if scene.scored.iter().any(|&s| s > 0.0) {
            scenes.push(scene);
        }
    }
    Ok(scenes)
}

/// Failure of a data, checkpoint or model file.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {message}")]
pub struct GstError {
    /// The file.
    pub path: String,
    /// What went wrong.
    pub message: String,
}

fn file_err(path: &Path, e: impl std::fmt::Display) -> GstError {
    GstError {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// A data file's first bytes; the last digit is [`FEATURES_VERSION`].
const MAGIC: &[u8; 8] = b"SONICGS3";
const _: () = assert!(MAGIC[7] == b'0' + FEATURES_VERSION as u8);

/// Writes `scenes` (only the rows in use) to `path`.
pub fn write_scenes(scenes: &[Scene], path: &Path) -> Result<(), GstError> {
    let file = std::fs::File::create(path).map_err(|e| file_err(path, e))?;
    let mut w = BufWriter::new(file);
    let mut put = |bytes: &[u8]| w.write_all(bytes).map_err(|e| file_err(path, e));
    write_body(scenes, &mut put)?;
    w.flush().map_err(|e| file_err(path, e))
}

fn write_body(
    scenes: &[Scene],
    put: &mut impl FnMut(&[u8]) -> Result<(), GstError>,
) -> Result<(), GstError> {
    put(MAGIC)?;
    put(&(scenes.len() as u64).to_le_bytes())?;
    for s in scenes {
        let n = s.inputs.mask.iter().filter(|&&m| m > 0.0).count();
        put(&[n as u8])?;
        for i in 0..n {
            let scored = [s.scored[i]];
            let values = s.inputs.hist[i]
                .iter()
                .chain(&s.inputs.pos[i])
                .chain(&scored)
                .chain(&s.target[i]);
            for v in values {
                put(&v.to_le_bytes())?;
            }
        }
    }
    Ok(())
}

/// Reads the scenes [`write_scenes`] wrote.
pub fn read_scenes(path: &Path) -> Result<Vec<Scene>, GstError> {
    let file = std::fs::File::open(path).map_err(|e| file_err(path, e))?;
    let mut r = BufReader::new(file);
    let mut take = |buf: &mut [u8]| r.read_exact(buf).map_err(|e| file_err(path, e));
    let mut magic = [0u8; 8];
    take(&mut magic)?;
    if &magic != MAGIC {
        return Err(file_err(
            path,
            format!(
                "not a sonic-train gst-data file of features version {FEATURES_VERSION} (write it again with gst-data)"
            ),
        ));
    }
    let mut n8 = [0u8; 8];
    take(&mut n8)?;
    let count = u64::from_le_bytes(n8) as usize;
    let per_row = FEATURES + 2 + 1 + OUTPUTS;
    let mut scenes = Vec::with_capacity(count);
    let mut row = vec![0u8; 4 * per_row];
    for _ in 0..count {
        let mut n = [0u8; 1];
        take(&mut n)?;
        let n = n[0] as usize;
        if n > ROWS {
            return Err(file_err(
                path,
                format!("a scene has {n} rows (at most {ROWS})"),
            ));
        }
        let mut s = Scene {
            inputs: Inputs::default(),
            scored: [0.0; ROWS],
            target: [[0.0; OUTPUTS]; ROWS],
        };
        for i in 0..n {
            take(&mut row)?;
            let v: Vec<f32> = row
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            s.inputs.hist[i].copy_from_slice(&v[..FEATURES]);
            s.inputs.pos[i].copy_from_slice(&v[FEATURES..FEATURES + 2]);
            s.inputs.mask[i] = 1.0;
            s.scored[i] = v[FEATURES + 2];
            s.target[i].copy_from_slice(&v[FEATURES + 3..]);
        }
        scenes.push(s);
    }
    Ok(scenes)
}

/// Writes the three splits of `episodes` (train, validation, test) to `dir`; returns the scene
/// counts.
pub fn write_data_set(
    world: &WorldConfig,
    episodes: [u64; 3],
    source: Source,
    tracks_every: u64,
    dir: &Path,
) -> Result<[usize; 3], GstError> {
    if tracks_every == 0 {
        return Err(file_err(dir, "tracks_every is 0: need 1 or more"));
    }
    std::fs::create_dir_all(dir).map_err(|e| file_err(dir, e))?;
    let mut sensing = Sensing::new()?;
    let mut counts = [0; 3];
    for (c, (split, n)) in counts.iter_mut().zip(
        [Split::Train, Split::Validation, Split::Test]
            .into_iter()
            .zip(episodes),
    ) {
        let mut w = World::new(world).map_err(|e| file_err(dir, e))?;
        let mut scenes: Vec<Scene> = Vec::new();
        for k in 0..n {
            for &tracks in source.tracks() {
                if source == Source::Both && tracks && k % tracks_every != 0 {
                    continue;
                }
                let sensing = if tracks { Some(&mut sensing) } else { None };
                scenes.extend(episode_scenes(&mut w, split.seed(k), world.dt_s, sensing)?);
            }
        }
        write_scenes(&scenes, &dir.join(split.file()))?;
        *c = scenes.len();
    }
    Ok(counts)
}

/// The predictor network (see the module documentation).
#[derive(Module, Debug)]
pub struct GstNet {
    /// History MLP, first layer.
    pub embed1: Linear,
    /// History MLP, second layer.
    pub embed2: Linear,
    /// Pair features embedding.
    pub edge: Linear,
    /// Query of a person.
    pub q: Linear,
    /// Key of a neighbour.
    pub k: Linear,
    /// Value of a neighbour.
    pub v: Linear,
    /// The pair's share of the key (no bias).
    pub k_edge: Linear,
    /// The pair's share of the value.
    pub v_edge: Linear,
    /// Attention output projection.
    pub out_proj: Linear,
    /// Decoder, first layer (person embedding and attention output).
    pub dec1: Linear,
    /// Decoder, second layer: the correction to constant velocity.
    pub dec2: Linear,
}

/// Inputs of a batch as tensors: `hist` [B, R, F], `pairs` [B, R, R, P], `mask` [B, R].
pub struct Batch {
    /// Velocity histories.
    pub hist: Tensor<3>,
    /// Pair features ([`Inputs::pairs`]).
    pub pairs: Tensor<4>,
    /// Rows in use.
    pub mask: Tensor<2>,
}

impl Batch {
    /// The inputs of `scenes`.
    pub fn of(scenes: &[&Inputs], dev: &Device) -> Self {
        let b = scenes.len();
        let flat = |f: &dyn Fn(&Inputs) -> Vec<f32>| scenes.iter().flat_map(|s| f(s)).collect();
        Self {
            hist: Tensor::from_data(
                TensorData::new(
                    flat(&|s| s.hist.as_flattened().to_vec()),
                    [b, ROWS, FEATURES],
                ),
                dev,
            ),
            pairs: Tensor::from_data(
                TensorData::new(
                    flat(&|s| {
                        let mut p = vec![0.0; ROWS * ROWS * PAIR_FEATURES];
                        s.pairs(&mut p);
                        p
                    }),
                    [b, ROWS, ROWS, PAIR_FEATURES],
                ),
                dev,
            ),
            mask: Tensor::from_data(TensorData::new(flat(&|s| s.mask.to_vec()), [b, ROWS]), dev),
        }
    }
}

/// The per-step multipliers of the constant-velocity term: (k + 1) dt for x and y of step k.
fn cv_steps(dt_s: f64) -> Vec<f32> {
    (0..OUTPUTS)
        .map(|i| ((i / 2 + 1) as f64 * dt_s) as f32)
        .collect()
}

impl GstNet {
    /// A fresh network from `seed`; the decoder's last layer starts near zero (constant velocity).
    pub fn new(seed: u64, dev: &Device) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut l = |i, o| linear(i, o, Init::Default, &mut rng, dev);
        let mut net = Self {
            embed1: l(FEATURES, EMBED),
            embed2: l(EMBED, EMBED),
            edge: l(PAIR_FEATURES, EDGE),
            q: l(EMBED, EMBED),
            k: l(EMBED, EMBED),
            v: l(EMBED, EMBED),
            k_edge: l(EDGE, EMBED),
            v_edge: l(EDGE, EMBED),
            out_proj: l(EMBED, EMBED),
            dec1: l(2 * EMBED, DECODER),
            dec2: l(DECODER, OUTPUTS),
        };
        // A key's bias is the same for every neighbour: the softmax cancels it.
        net.k_edge.bias = None;
        let mut params: Vec<Vec<f32>> = flatten(&net).into_iter().map(|p| p.values).collect();
        let n = params.len();
        for v in &mut params[n - 2..] {
            v.iter_mut().for_each(|x| *x *= 0.01);
        }
        load(net, &params)
    }

    /// The predicted future [B, R, 2 K], m from each current position.
    pub fn forward(&self, x: &Batch, dt_s: f64) -> Tensor<3> {
        let [b, r, _] = x.hist.dims();
        let (h, d) = (HEADS, EMBED / HEADS);
        let e = relu(
            self.embed2
                .forward(relu(self.embed1.forward(x.hist.clone()))),
        );
        let edge = relu(self.edge.forward(x.pairs.clone()));
        // Heads first: [B, H, R, d].
        let heads = |t: Tensor<3>| -> Tensor<4> { t.reshape([b, r, h, d]).swap_dims(1, 2) };
        let q = heads(self.q.forward(e.clone()));
        let k = heads(self.k.forward(e.clone()));
        let v = heads(self.v.forward(e.clone()));
        // score[i, j, h] = q_ih . (k_jh + K_h edge_ij): the pair's share through u_ih = K_h^T q_ih,
        // so that no [R, R, EMBED] tensor is formed (the same for the values below).
        // Neighbours last ([B, H, R_i, R_j]): tract's softmax is fast only over the last axis.
        let u = q.clone().matmul(per_head(&self.k_edge, Role::Key, b)); // [B, H, R, C]
        let s_pair = edge
            .clone()
            .matmul(u.permute([0, 2, 3, 1]))
            .permute([0, 3, 1, 2]);
        let s_node = q.matmul(k.swap_dims(2, 3));
        let scores = (s_node + s_pair).mul_scalar(1.0 / (d as f32).sqrt());
        // Absent neighbours: -1e9 added (their weight is 0).
        let absent: Tensor<4> = (x.mask.clone().reshape([b, 1, 1, r]) - 1.0) * (-MASKED_LOGIT);
        let scores = scores + absent;
        let a = softmax(scores, 3); // [B, H, R_i, R_j]
        // msg_ih = sum_j a_ijh (v_jh + V_h edge_ij) + bias = a v + V_h (sum_j a_ijh edge_ij) + bias.
        let m_node = a.clone().matmul(v); // [B, H, R, d]
        let pooled = a.swap_dims(1, 2).matmul(edge).swap_dims(1, 2); // [B, H, R, C]
        let m_pair = pooled.matmul(per_head(&self.v_edge, Role::Value, b)); // [B, H, R, d]
        let msg: Tensor<3> = (m_node + m_pair).swap_dims(1, 2).reshape([b, r, EMBED]);
        let msg = match &self.v_edge.bias {
            Some(bias) => msg + bias.val().reshape([1, 1, EMBED]),
            None => msg,
        };
        let msg = self.out_proj.forward(msg);
        let hidden = relu(self.dec1.forward(Tensor::cat(vec![e, msg], 2)));
        constant_velocity(x.hist.clone(), dt_s) + self.dec2.forward(hidden)
    }
}

/// How a pair projection's weight [C, H d] is laid out per head: a key's as [H, d, C], a value's as
/// [H, C, d].
#[derive(Clone, Copy, PartialEq)]
enum Role {
    Key,
    Value,
}

impl Role {
    /// The permutation of the weight seen as [C, H, d].
    fn perm(self) -> [usize; 3] {
        match self {
            Self::Key => [1, 2, 0],
            Self::Value => [1, 0, 2],
        }
    }
}

/// `l`'s weight laid out per head as `role` says, expanded to a batch of `b`: [B, H, ., .].
fn per_head(l: &Linear, role: Role, b: usize) -> Tensor<4> {
    let w: Tensor<3> = l.weight.val().reshape([EDGE, HEADS, EMBED / HEADS]);
    let w = w.permute(role.perm());
    let [h, x, y] = w.dims();
    w.unsqueeze_dim::<4>(0).expand([b, h, x, y])
}

/// The constant-velocity extrapolation of the last velocity of `hist` [B, R, F]: [B, R, 2 K].
fn constant_velocity(hist: Tensor<3>, dt_s: f64) -> Tensor<3> {
    let dev = hist.device();
    let vel = hist.narrow(2, FEATURES - 2, 2);
    let steps = Tensor::<1>::from_data(TensorData::new(cv_steps(dt_s), [OUTPUTS]), &dev)
        .reshape([1, 1, OUTPUTS]);
    Tensor::cat(vec![vel; PRED_STEPS], 2) * steps
}

/// ADE and FDE of `future` [B, R, 2 K] against `target` over the rows where `scored` [B, R] is 1:
/// (mean ADE, mean FDE) as tensors of one element.
fn errors(future: Tensor<3>, target: Tensor<3>, scored: Tensor<2>) -> (Tensor<1>, Tensor<1>) {
    let [b, r, _] = future.dims();
    let d: Tensor<4> = (future - target).reshape([b, r, PRED_STEPS, 2]);
    let dist: Tensor<3> = (d.powi_scalar(2).sum_dim(3) + ADE_EPS)
        .sqrt()
        .reshape([b, r, PRED_STEPS]);
    let n = scored.clone().sum().clamp_min(1.0);
    let ade = (dist.clone().mean_dim(2).reshape([b, r]) * scored.clone()).sum() / n.clone();
    let fde = (dist.narrow(2, PRED_STEPS - 1, 1).reshape([b, r]) * scored).sum() / n;
    (ade, fde)
}

/// Targets and loss rows of `scenes` as tensors.
fn targets(scenes: &[&Scene], dev: &Device) -> (Tensor<3>, Tensor<2>) {
    let b = scenes.len();
    let t: Vec<f32> = scenes
        .iter()
        .flat_map(|s| s.target.as_flattened().to_vec())
        .collect();
    let m: Vec<f32> = scenes.iter().flat_map(|s| s.scored.to_vec()).collect();
    (
        Tensor::from_data(TensorData::new(t, [b, ROWS, OUTPUTS]), dev),
        Tensor::from_data(TensorData::new(m, [b, ROWS]), dev),
    )
}

/// `scene` rotated by `angle` about the origin (velocities, positions and targets alike), its
/// velocities and futures scaled by `speed`: the same people walking faster or slower.
pub fn augmented(scene: &Scene, angle: f64, speed: f64) -> Scene {
    let (s, c) = (angle.sin() as f32, angle.cos() as f32);
    let transform = |v: &mut [f32], k: f32| {
        for p in v.chunks_exact_mut(2) {
            let (x, y) = (p[0], p[1]);
            p[0] = k * (c * x - s * y);
            p[1] = k * (s * x + c * y);
        }
    };
    let k = speed as f32;
    let mut out = scene.clone();
    // The first value is the source flag; the rest are vectors.
    out.inputs
        .hist
        .iter_mut()
        .for_each(|h| transform(&mut h[1..], k));
    out.inputs.pos.iter_mut().for_each(|p| transform(p, 1.0));
    out.target.iter_mut().for_each(|t| transform(t, k));
    out
}

/// Mean ADE / FDE over `scenes`, of the network and of constant velocity (its last velocity), each
/// weighted by scored people: ([net ADE, net FDE], [CV ADE, CV FDE]).
pub fn evaluate(net: &GstNet, scenes: &[Scene], dt_s: f64, dev: &Device) -> ([f64; 2], [f64; 2]) {
    let (mut sum, mut cv_sum, mut n) = ([0.0; 2], [0.0; 2], 0.0);
    for chunk in scenes.chunks(256) {
        let refs: Vec<&Scene> = chunk.iter().collect();
        let inputs: Vec<&Inputs> = refs.iter().map(|s| &s.inputs).collect();
        let batch = Batch::of(&inputs, dev);
        let (target, scored) = targets(&refs, dev);
        let cv = constant_velocity(batch.hist.clone(), dt_s);
        let m = f64::from(scored.clone().sum().into_scalar::<f32>());
        let (a, f) = errors(net.forward(&batch, dt_s), target.clone(), scored.clone());
        let (ca, cf) = errors(cv, target, scored);
        for (acc, t) in sum.iter_mut().zip([a, f]) {
            *acc += m * f64::from(t.into_scalar::<f32>());
        }
        for (acc, t) in cv_sum.iter_mut().zip([ca, cf]) {
            *acc += m * f64::from(t.into_scalar::<f32>());
        }
        n += m;
    }
    let n = f64::max(n, 1.0);
    (sum.map(|s| s / n), cv_sum.map(|s| s / n))
}

/// Training settings of the predictor.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GstTrainConfig {
    /// Seed of the initial weights, the shuffles and the augmentations.
    pub seed: u64,
    /// Passes over the training split.
    pub epochs: u64,
    /// Scenes per gradient step.
    pub batch: usize,
    /// Adam's learning rate at the start; it falls linearly to `lr_final`.
    pub lr: f64,
    /// Learning rate at the end.
    pub lr_final: f64,
    /// Global gradient-norm clip.
    pub max_grad_norm: f64,
    /// Frame period (the world's dt).
    pub dt_s: f64,
    /// Range of the random factor on each training scene's velocities and futures ([1, 1]: none).
    /// Faster people than the data set's at most 1.5 m/s (the rushing scenario's 2 m/s).
    pub speed_scale: [f64; 2],
}

impl Default for GstTrainConfig {
    fn default() -> Self {
        Self {
            seed: 42,
            epochs: 8,
            batch: 32,
            lr: 1e-3,
            lr_final: 1e-4,
            max_grad_norm: 1.0,
            dt_s: 0.25,
            speed_scale: [0.75, 1.5],
        }
    }
}

/// A predictor run's state after an epoch (`checkpoint.json` in its directory).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct GstCheckpoint {
    /// The run's settings.
    pub config: GstTrainConfig,
    /// Epochs done.
    pub epochs_done: u64,
    /// The network's parameters.
    pub params: Vec<FlatParam>,
    /// The optimiser.
    pub adam: Adam,
    /// (epoch, training loss) every few steps.
    pub loss: Vec<(f64, f64)>,
    /// (epoch, validation ADE, FDE) after each epoch.
    pub validation: Vec<(f64, f64, f64)>,
    /// Constant velocity's validation ADE, FDE.
    pub cv_validation: (f64, f64),
    /// The best validation ADE so far and its parameters (what is exported).
    pub best: Option<(f64, Vec<FlatParam>)>,
}

/// Trains (or continues) a predictor in `out` on the data set in `data`; `progress` is told the
/// scenes done out of the total after every step. Writes `checkpoint.json` after every epoch.
pub fn train(
    config: &GstTrainConfig,
    data: &Path,
    out: &Path,
    mut progress: impl FnMut(u64, u64, f64),
) -> Result<GstCheckpoint, GstError> {
    let [lo, hi] = config.speed_scale;
    if !(lo > 0.0 && lo <= hi && hi <= 10.0) {
        return Err(GstError {
            path: "the predictor's training config".into(),
            message: format!("speed_scale [{lo}, {hi}]: need 0 < low <= high <= 10"),
        });
    }
    std::fs::create_dir_all(out).map_err(|e| file_err(out, e))?;
    let ck_path = out.join("checkpoint.json");
    let train_set = read_scenes(&data.join(Split::Train.file()))?;
    let val_set = read_scenes(&data.join(Split::Validation.file()))?;
    let dev = Device::flex().autodiff();
    let eval_dev = Device::flex();
    let mut ck = if ck_path.exists() {
        let text = std::fs::read_to_string(&ck_path).map_err(|e| file_err(&ck_path, e))?;
        let ck: GstCheckpoint = serde_json::from_str(&text).map_err(|e| file_err(&ck_path, e))?;
        if ck.config != *config {
            return Err(file_err(&ck_path, "the run's config differs from this one"));
        }
        ck
    } else {
        let params = flatten(&GstNet::new(config.seed, &dev));
        let sizes: Vec<usize> = params.iter().map(|p| p.values.len()).collect();
        let cv = evaluate(
            &GstNet::new(config.seed, &eval_dev),
            &val_set,
            config.dt_s,
            &eval_dev,
        )
        .1;
        GstCheckpoint {
            config: config.clone(),
            epochs_done: 0,
            params,
            adam: Adam::new(config.lr, 1e-8, &sizes),
            loss: Vec::new(),
            validation: Vec::new(),
            cv_validation: (cv[0], cv[1]),
            best: None,
        }
    };
    let per_epoch = train_set.len().div_ceil(config.batch) as u64;
    let total = per_epoch * config.epochs;
    let mut values: Vec<Vec<f32>> = ck.params.iter().map(|p| p.values.clone()).collect();
    for epoch in ck.epochs_done..config.epochs {
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed ^ (0x95_7000 + epoch));
        let mut order: Vec<usize> = (0..train_set.len()).collect();
        order.shuffle(&mut rng);
        let mut loss_sum = (0.0, 0);
        for (i, chunk) in order.chunks(config.batch).enumerate() {
            let step = epoch * per_epoch + i as u64;
            let frac = step as f64 / total.max(1) as f64;
            ck.adam.lr = config.lr + (config.lr_final - config.lr) * frac;
            let scenes: Vec<Scene> = chunk
                .iter()
                .map(|&j| {
                    let angle = rng.random::<f64>() * std::f64::consts::TAU;
                    let [lo, hi] = config.speed_scale;
                    let speed = if hi > lo {
                        rng.random_range(lo..hi)
                    } else {
                        lo
                    };
                    augmented(&train_set[j], angle, speed)
                })
                .collect();
            let refs: Vec<&Scene> = scenes.iter().collect();
            let inputs: Vec<&Inputs> = refs.iter().map(|s| &s.inputs).collect();
            let net = load(GstNet::new(config.seed, &dev), &values);
            let batch = Batch::of(&inputs, &dev);
            let (target, scored) = targets(&refs, &dev);
            let (ade, _) = errors(net.forward(&batch, config.dt_s), target, scored);
            let l = f64::from(ade.clone().into_scalar::<f32>());
            if !l.is_finite() {
                return Err(file_err(
                    out,
                    format!("epoch {epoch} step {i}: the loss is {l}"),
                ));
            }
            let g = ade.backward();
            let mut grads = gradients(&net, &g);
            clip_global_norm(&mut grads, config.max_grad_norm);
            ck.adam.step(&mut values, &grads);
            loss_sum = (loss_sum.0 + l, loss_sum.1 + 1);
            if loss_sum.1 == 50 || i as u64 + 1 == per_epoch {
                let x = epoch as f64 + (i + 1) as f64 / per_epoch as f64;
                ck.loss.push((x, loss_sum.0 / f64::from(loss_sum.1)));
                loss_sum = (0.0, 0);
            }
            progress(step + 1, total, l);
        }
        let net = load(GstNet::new(config.seed, &eval_dev), &values);
        let ([ade, fde], _) = evaluate(&net, &val_set, config.dt_s, &eval_dev);
        ck.validation.push(((epoch + 1) as f64, ade, fde));
        ck.epochs_done = epoch + 1;
        for (p, v) in ck.params.iter_mut().zip(&values) {
            p.values.clone_from(v);
        }
        if ck.best.as_ref().is_none_or(|(b, _)| ade < *b) {
            ck.best = Some((ade, ck.params.clone()));
        }
        let text = serde_json::to_string(&ck).map_err(|e| file_err(&ck_path, e))?;
        let tmp = ck_path.with_extension("tmp");
        std::fs::write(&tmp, text).map_err(|e| file_err(&tmp, e))?;
        std::fs::rename(&tmp, &ck_path).map_err(|e| file_err(&ck_path, e))?;
    }
    Ok(ck)
}

/// The network of `params` (from [`flatten`] of a [`GstNet`]).
pub fn network(params: &[FlatParam], dev: &Device) -> GstNet {
    let values: Vec<Vec<f32>> = params.iter().map(|p| p.values.clone()).collect();
    load(GstNet::new(0, dev), &values)
}

/// Writes `net` as ONNX to `path` with the metadata [`sonic_models::gst::GstPredictor`] checks.
pub fn export(net: &GstNet, dt_s: f64, path: &Path) -> Result<(), GstError> {
    let model = onnx_model(net, dt_s).map_err(|e| file_err(path, e))?;
    std::fs::write(path, model.encode_to_vec()).map_err(|e| file_err(path, e))
}

/// The ONNX model of `net` (the arithmetic of [`GstNet::forward`], op for op, batch 1).
pub fn onnx_model(net: &GstNet, dt_s: f64) -> Result<pb::ModelProto, ExportError> {
    let (r, h, d) = (ROWS as i64, HEADS as i64, (EMBED / HEADS) as i64);
    let mut g = Graph::default();
    let (hist, pairs, mask) = ("hist", "pairs", "mask");
    let e1 = g.linear(hist, &net.embed1, "embed1")?;
    let e1 = g.op("Relu", &[&e1], vec![]);
    let e = g.linear(&e1, &net.embed2, "embed2")?;
    let e = g.op("Relu", &[&e], vec![]);
    let edge = g.linear(pairs, &net.edge, "edge")?;
    let edge = g.op("Relu", &[&edge], vec![]);
    let heads = |g: &mut Graph, x: &str| {
        let t = g.reshape(x, &[1, r, h, d]);
        g.transpose(&t, &[0, 2, 1, 3])
    };
    // The scores' 1/sqrt(d) is folded into the query.
    let q = g.linear_scaled(&e, &net.q, 1.0 / (d as f32).sqrt(), "q")?;
    let q = heads(&mut g, &q);
    let k = g.linear(&e, &net.k, "k")?;
    let k = heads(&mut g, &k);
    let v = g.linear(&e, &net.v, "v")?;
    let v = heads(&mut g, &v);
    let wk = g.per_head(&net.k_edge, Role::Key)?;
    let u = g.op("MatMul", &[&q, &wk], vec![]);
    let ut = g.transpose(&u, &[0, 2, 3, 1]);
    let s_pair = g.op("MatMul", &[&edge, &ut], vec![]);
    let s_pair = g.transpose(&s_pair, &[0, 3, 1, 2]);
    let kt = g.transpose(&k, &[0, 1, 3, 2]);
    let s_node = g.op("MatMul", &[&q, &kt], vec![]);
    let scores = g.op("Add", &[&s_node, &s_pair], vec![]);
    let one = g.scalar(1.0);
    let big = g.scalar(-MASKED_LOGIT);
    let absent = g.op("Sub", &[mask, &one], vec![]);
    let absent = g.op("Mul", &[&absent, &big], vec![]);
    let absent = g.reshape(&absent, &[1, 1, 1, r]);
    let scores = g.op("Add", &[&scores, &absent], vec![]);
    let a = g.op("Softmax", &[&scores], vec![attr_int("axis", 3)]);
    let m_node = g.op("MatMul", &[&a, &v], vec![]);
    let at = g.transpose(&a, &[0, 2, 1, 3]);
    let pooled = g.op("MatMul", &[&at, &edge], vec![]);
    let pooled = g.transpose(&pooled, &[0, 2, 1, 3]);
    let wv = g.per_head(&net.v_edge, Role::Value)?;
    let m_pair = g.op("MatMul", &[&pooled, &wv], vec![]);
    let m = g.op("Add", &[&m_node, &m_pair], vec![]);
    let m = g.transpose(&m, &[0, 2, 1, 3]);
    let msg = g.reshape(&m, &[1, r, EMBED as i64]);
    let bias = net
        .v_edge
        .bias
        .as_ref()
        .ok_or(ExportError::Weights("v_edge"))?;
    let bias = bias
        .val()
        .into_data()
        .try_to_vec::<f32>()
        .map_err(|_| ExportError::Weights("v_edge"))?;
    let bias = g.float("v_edge", &[EMBED as i64], bias);
    let msg = g.op("Add", &[&msg, &bias], vec![]);
    let msg = g.linear(&msg, &net.out_proj, "out_proj")?;
    let cat = g.op("Concat", &[&e, &msg], vec![attr_int("axis", 2)]);
    let hid = g.linear(&cat, &net.dec1, "dec1")?;
    let hid = g.op("Relu", &[&hid], vec![]);
    let corr = g.linear(&hid, &net.dec2, "dec2")?;
    let vel = g.slice(hist, 2, FEATURES - 2, FEATURES);
    let vels: Vec<&str> = vec![vel.as_str(); PRED_STEPS];
    let vrep = g.op("Concat", &vels, vec![attr_int("axis", 2)]);
    let steps = g.float("steps", &[OUTPUTS as i64], cv_steps(dt_s));
    let cv = g.op("Mul", &[&vrep, &steps], vec![]);
    g.op_named("Add", &[&cv, &corr], vec![], "future");
    let meta = [
        (sonic_models::gst::keys::KIND, MODEL_KIND.to_string()),
        (sonic_models::gst::keys::DT_S, dt_s.to_string()),
        (
            sonic_models::gst::keys::FEATURES_VERSION,
            FEATURES_VERSION.to_string(),
        ),
    ];
    Ok(model_proto(
        g,
        "sonic_gst_predictor",
        &[
            (hist, &[1, r, FEATURES as i64]),
            (pairs, &[1, r, r, PAIR_FEATURES as i64]),
            (mask, &[1, r]),
        ],
        &[("future", &[1, r, OUTPUTS as i64])],
        &meta,
    ))
}

impl Graph {
    /// A pair projection's weight as a constant laid out per head (see [`per_head`]).
    fn per_head(&mut self, l: &Linear, role: Role) -> Result<String, ExportError> {
        let w: Tensor<3> = l.weight.val().reshape([EDGE, HEADS, EMBED / HEADS]);
        let w = w.permute(role.perm());
        let dims: Vec<i64> = w.dims().iter().map(|&x| x as i64).collect();
        let values = w
            .into_data()
            .try_to_vec::<f32>()
            .map_err(|_| ExportError::Weights("pair projection"))?;
        Ok(self.float("pair", &dims, values))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use sonic_models::gst::GstPredictor;
    use sonic_models::predict::Predictor;
    use sonic_models::track::Track;

    fn scenes(n: usize) -> Vec<Scene> {
        let mut w = World::new(&WorldConfig::default()).unwrap();
        let mut out = episode_scenes(&mut w, Split::Test.seed(0), 0.25, None).unwrap();
        out.truncate(n);
        out
    }

    #[test]
    fn tracked_histories_are_scored_against_the_nearest_persons_true_future() {
        let mut w = World::new(&WorldConfig::default()).unwrap();
        let mut sensing = Sensing::new().unwrap();
        let seed = Split::Test.seed(0);
        let tracked = episode_scenes(&mut w, seed, 0.25, Some(&mut sensing)).unwrap();
        let truth = episode_scenes(&mut w, seed, 0.25, None).unwrap();
        let rows = |scenes: &[Scene]| -> usize {
            let n = scenes
                .iter()
                .flat_map(|s| s.scored)
                .filter(|&s| s > 0.0)
                .count();
            assert!(n > 0);
            n
        };
        // The tracker misses people the truth has; its histories start later.
        assert!(rows(&tracked) < rows(&truth));
        for s in &tracked {
            for (i, t) in s
                .target
                .iter()
                .enumerate()
                .filter(|&(i, _)| s.scored[i] > 0.0)
            {
                // A person walks at most 0.5 m a step; the track is within MATCH_M of it.
                let first = Vector2::new(t[0], t[1]).norm();
                assert!(
                    first < 0.5 + MATCH_M as f32,
                    "row {i}: first step {first} m"
                );
            }
        }
    }

    #[test]
    fn every_nth_episode_is_also_taken_from_tracks() {
        let dir = std::env::temp_dir().join(format!("sonic-gst-{}-every", std::process::id()));
        let world = WorldConfig::default();
        let count = |source, every| write_data_set(&world, [3, 0, 0], source, every, &dir).unwrap();
        let truth = count(Source::Truth, 1)[0];
        let tracks = count(Source::Tracks, 1)[0];
        let both = count(Source::Both, 1)[0];
        assert_eq!(both, truth + tracks);
        // Episodes 0 and 2 of 3 from tracks as well; the truth's scenes are all there.
        let some = count(Source::Both, 2)[0];
        assert!(some > truth && some < both, "{truth} {some} {both}");
        let scenes = read_scenes(&dir.join(Split::Train.file())).unwrap();
        let exact = scenes.iter().filter(|s| s.inputs.hist[0][0] == 1.0).count();
        assert_eq!(exact, truth);
        assert!(write_data_set(&world, [1, 0, 0], Source::Both, 0, &dir).is_err());
        std::fs::remove_dir_all(&dir).ok();
    }

    /// A network whose every weight is drawn at random (no near-zero last layer).
    fn random_net(dev: &Device) -> GstNet {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let values: Vec<Vec<f32>> = flatten(&GstNet::new(1, dev))
            .iter()
            .map(|p| {
                p.values
                    .iter()
                    .map(|_| rng.random_range(-0.3..0.3))
                    .collect()
            })
            .collect();
        load(GstNet::new(1, dev), &values)
    }

    fn exported(net: &GstNet, name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("sonic-gst-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("gst.onnx");
        export(net, 0.25, &path).unwrap();
        path
    }

    #[test]
    fn the_onnx_export_equals_the_burn_forward_pass() {
        let dev = Device::flex();
        let net = random_net(&dev);
        let path = exported(&net, "export");
        let mut tract = GstPredictor::load(&path, 0.25).unwrap();
        let mut worst = 0.0f32;
        for s in scenes(40).iter().step_by(8) {
            let burn = net.forward(&Batch::of(&[&s.inputs], &dev), 0.25);
            let burn = burn.into_data().try_to_vec::<f32>().unwrap();
            let ours = tract.forward(&s.inputs).unwrap();
            for (a, b) in ours.as_flattened().iter().zip(&burn) {
                worst = worst.max((a - b).abs());
            }
            assert!(burn.iter().any(|v| v.abs() > 0.1), "a degenerate output");
        }
        assert!(worst <= 1e-5, "max abs difference {worst}");
        // A file for another frame period is refused, naming the key.
        let err = GstPredictor::load(&path, 0.1).unwrap_err().to_string();
        assert!(err.contains("sonic.dt_s"), "{err}");
    }

    #[test]
    fn a_person_seen_in_fewer_than_two_frames_gets_no_learned_prediction() {
        let dev = Device::flex();
        let path = exported(&random_net(&dev), "frames");
        let mut p = GstPredictor::load(&path, 0.25).unwrap();
        let track = |id, x: f64| Track {
            id,
            pos: Vector2::new(x, 1.0),
            vel: Vector2::new(1.0, 0.0),
            radius_m: 0.3,
            observed: true,
            reported: true,
        };
        let mut tracks = TrackSet::default();
        tracks.tracks.push(track(1, 0.0)).unwrap();
        let mut out = sonic_models::predict::PredictionSet::default();
        p.step(&tracks, &mut out).unwrap();
        // Constant velocity: 1 m/s along x, 0.25 s a step.
        let cv = |q: &sonic_models::predict::PersonPrediction| {
            q.future
                .iter()
                .enumerate()
                .all(|(k, f)| (f - q.pos - Vector2::new(0.25 * (k + 1) as f64, 0.0)).norm() < 1e-12)
        };
        assert!(cv(&out.people[0]), "one frame: constant velocity");
        tracks.tracks[0] = track(1, 0.25);
        tracks.tracks.push(track(2, 3.0)).unwrap();
        p.step(&tracks, &mut out).unwrap();
        assert!(!cv(&out.people[0]), "two frames: learned");
        assert!(cv(&out.people[1]), "a newcomer: constant velocity");
    }

    #[test]
    fn scenes_survive_the_file_and_rotation_keeps_distances() {
        let s = scenes(30);
        assert!(s.len() == 30 && s.iter().all(|x| x.scored.iter().any(|&v| v > 0.0)));
        let dir = std::env::temp_dir().join(format!("sonic-gst-{}-file", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("x.bin");
        write_scenes(&s, &path).unwrap();
        assert_eq!(read_scenes(&path).unwrap(), s);
        std::fs::write(&path, b"garbage!").unwrap();
        assert!(
            read_scenes(&path)
                .unwrap_err()
                .to_string()
                .contains("x.bin")
        );
        let norm = |v: &[f32]| v[0].hypot(v[1]);
        let r = augmented(&s[3], 1.1, 1.0);
        assert!((norm(&r.target[0][8..]) - norm(&s[3].target[0][8..])).abs() < 1e-5);
        assert!((norm(&r.target[0][8..]) - norm(&s[3].target[0][..2])).abs() > 0.0);
        let fast = augmented(&s[3], 1.1, 1.5);
        assert!((norm(&fast.target[0][8..]) - 1.5 * norm(&r.target[0][8..])).abs() < 1e-5);
        let last = FEATURES - 2;
        assert!(
            (norm(&fast.inputs.hist[0][last..]) - 1.5 * norm(&r.inputs.hist[0][last..])).abs()
                < 1e-5
        );
        assert_eq!(norm(&fast.inputs.pos[0]), norm(&r.inputs.pos[0]));
        // The source flag (true states here) is neither turned nor scaled.
        assert_eq!(s[3].inputs.hist[0][0], 1.0);
        assert_eq!(fast.inputs.hist[0][0], 1.0);
    }

    #[test]
    fn training_fits_the_training_scenes_and_resumes() {
        let dir = std::env::temp_dir().join(format!("sonic-gst-{}-train", std::process::id()));
        let data = dir.join("data");
        std::fs::create_dir_all(&data).unwrap();
        // People who walk 1.5 times as fast as their last velocity says: far from constant
        // velocity, and learnable from the inputs (rotations keep it so).
        let mut all = scenes(120);
        for s in &mut all {
            for (t, h) in s.target.iter_mut().zip(&s.inputs.hist) {
                for (i, x) in t.iter_mut().enumerate() {
                    *x = 1.5 * h[FEATURES - 2 + i % 2] * 0.25 * (i / 2 + 1) as f32;
                }
            }
        }
        write_scenes(&all[..96], &data.join(Split::Train.file())).unwrap();
        write_scenes(&all[96..], &data.join(Split::Validation.file())).unwrap();
        let cfg = GstTrainConfig {
            epochs: 4,
            batch: 8,
            lr: 3e-3,
            ..Default::default()
        };
        let run = dir.join("run");
        let ck = train(&cfg, &data, &run, |_, _, _| {}).unwrap();
        assert_eq!((ck.epochs_done, ck.validation.len()), (4, 4));
        // The same config resumes (nothing left to do); another one is refused.
        let again = train(&cfg, &data, &run, |_, _, _| panic!("no step to take")).unwrap();
        assert_eq!(again.epochs_done, 4);
        let other = GstTrainConfig {
            epochs: 5,
            ..cfg.clone()
        };
        assert!(train(&other, &data, &run, |_, _, _| {}).is_err());
        let dev = Device::flex();
        let fresh = evaluate(&GstNet::new(cfg.seed, &dev), &all[..96], 0.25, &dev);
        let params: Vec<FlatParam> = ck.params.clone();
        let trained = evaluate(&network(&params, &dev), &all[..96], 0.25, &dev);
        assert!(
            trained.0[0] < 0.5 * fresh.0[0],
            "training ADE {} after training, {} before",
            trained.0[0],
            fresh.0[0]
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
