//! Dynamically-tuned adaptive conformal inference (stage 4; reference: dt_aci/one_step_dtai.py, the paper's "DtACI";
//! Gibbs and Candès, "Conformal inference for online prediction with arbitrary distribution shifts").
//!
//! For every person and every horizon h = 1..5 a learner keeps M = 3 experts, each an adaptive
//! conformal threshold q_k with its own step size gamma_k. The output radius delta_hat_{h} is the
//! threshold of one expert drawn at random from the experts' weights; the weights favour experts
//! with a small pinball loss. Target: the true position lies within delta_hat of the prediction
//! with probability 1 - alpha = 0.9.
//!
//! State lifecycle (our fix): a person's learners are created the first time its track appears,
//! dropped the first step it is absent, and a horizon is scored only when the track was measured in
//! every step since the prediction being scored was made, so no score ever spans a visibility gap
//! (the reference scores against predictions from before the gap). Memory is bounded: per
//! person, 5 learners and the last 5 predictions (the reference's logs grow forever).
//!
//! Three settings beyond the reference, off by default ([`DtAciConfig::population_prior`],
//! [`DtAciConfig::score_issued`], [`DtAciConfig::calibration_rate`]): a population learner per
//! horizon, learning once per step from every person's scores, that new people start from;
//! experts judged by the thresholds they issued with the prediction being scored; and a target
//! per horizon, shared by every learner, that moves until the radii as issued cover 1 - alpha of
//! the later positions.
//!
//! Capacity: [`MAX_TRACKS`] people. A person beyond it gets the initial radii q0 and learns
//! nothing until a slot frees up. The expert draws come from one seeded `ChaCha8Rng`, consumed in
//! input order, so equal inputs give equal outputs.

use nalgebra::Vector2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::config::{ConfigError, Validate, check_range};
use crate::error::Error;
use crate::predict::{PRED_STEPS, PredictionSet};
use crate::track::MAX_TRACKS;

/// Number of experts M per learner (the reference's gamma = 0.05, 0.1, 0.2).
pub const EXPERTS: usize = 3;

/// Settings of [`DtAci`]; the defaults are the reference's.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DtAciConfig {
    /// Miscoverage target alpha (0.1: 90% coverage).
    pub alpha: f64,
    /// Step sizes gamma_k of the experts.
    pub gammas: [f64; EXPERTS],
    /// Weight mixing sigma (1/1000).
    pub sigma: f64,
    /// Learning rate eta of the exponential weights (2.72).
    pub eta: f64,
    /// Initial threshold q0 for horizons 1..5, metres (h / 10).
    pub initial_m: [f64; PRED_STEPS],
    /// Seed of the expert-draw RNG.
    pub seed: u64,
    /// Score each expert's threshold as it was issued with the prediction being scored, instead
    /// of the threshold in force when the score arrives h steps later (the reference's). The
    /// radius the policy acts on is the issued one, so this is what its coverage is calibrated
    /// on; the thresholds still move from where they are now.
    pub score_issued: bool,
    /// A person's learner for horizon h starts, at its first score, from a population learner
    /// fed with every person's scores for h, and issues the population's radius until then
    /// (instead of starting from `initial_m` and issuing it): a new track, or one an ID switch
    /// restarted, does not begin from scratch.
    pub population_prior: bool,
    /// Step size, per score, of the miscoverage target every learner of a horizon aims at (0:
    /// `alpha` itself, the reference's). Above 0, horizon h's target starts at `alpha` and, once
    /// per step, moves by this rate times the sum over that step's scores of (alpha - 1 where the
    /// score fell outside the radius issued with its prediction, else 0): adaptive conformal
    /// inference over every person's learners at once, so that the radii as issued (the ones the
    /// policy acted on) cover 1 - alpha of the later positions in the long run, whatever the lag
    /// between issue and score or short tracks cost the per-person learners. The target is held
    /// within [-1, 1] (below 0 every learner of the horizon grows its radius).
    pub calibration_rate: f64,
    /// Judge the experts by the pinball loss of the 1 - alpha quantile, which the radius is:
    /// a miss by u costs (1 - alpha) u, a cover by u costs alpha u. The reference's loss,
    /// alpha u - min(u, 0) with u = s - q, weighs them the other way round (a cover costs nine
    /// times a miss), so the weights favour the expert with the smallest threshold and the
    /// issued radius covers less than each expert's own threshold does.
    pub quantile_loss: bool,
}

impl Default for DtAciConfig {
    fn default() -> Self {
        Self {
            alpha: 0.1,
            gammas: [0.05, 0.1, 0.2],
            sigma: 1e-3,
            eta: 2.72,
            initial_m: [0.1, 0.2, 0.3, 0.4, 0.5],
            seed: 0,
            score_issued: false,
            population_prior: false,
            calibration_rate: 0.0,
            quantile_loss: false,
        }
    }
}

impl Validate for DtAciConfig {
    /// Checks every field; the error names the first bad one.
    fn validate(&self) -> Result<(), ConfigError> {
        check_range("dtaci.alpha", self.alpha, 1e-6, 1.0 - 1e-6)?;
        const GAMMA_FIELDS: [&str; EXPERTS] =
            ["dtaci.gammas[0]", "dtaci.gammas[1]", "dtaci.gammas[2]"];
        for (g, field) in self.gammas.iter().zip(GAMMA_FIELDS) {
            check_range(field, *g, 0.0, 10.0)?;
        }
        check_range("dtaci.sigma", self.sigma, 0.0, 1.0)?;
        check_range("dtaci.eta", self.eta, 0.0, 1e3)?;
        check_range("dtaci.calibration_rate", self.calibration_rate, 0.0, 1.0)?;
        const Q0_FIELDS: [&str; PRED_STEPS] = [
            "dtaci.initial_m[0]",
            "dtaci.initial_m[1]",
            "dtaci.initial_m[2]",
            "dtaci.initial_m[3]",
            "dtaci.initial_m[4]",
        ];
        for (q, field) in self.initial_m.iter().zip(Q0_FIELDS) {
            check_range(field, *q, 0.0, 100.0)?;
        }
        Ok(())
    }
}

/// One horizon's learner: M experts with thresholds and weights.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Learner {
    /// Threshold q_k of each expert, metres.
    pub q: [f64; EXPERTS],
    /// Weight w_k of each expert (normalised to sum 1 after the first update).
    pub w: [f64; EXPERTS],
    /// The expert whose threshold is currently issued.
    pub expert: usize,
    /// Whether any score has been observed yet.
    pub scored: bool,
}

impl Learner {
    /// A fresh learner: every q_k = q0, w = 1, a uniformly drawn expert.
    pub fn new(q0: f64, rng: &mut impl Rng) -> Self {
        Self {
            q: [q0; EXPERTS],
            w: [1.0; EXPERTS],
            expert: rng.random_range(0..EXPERTS),
            scored: false,
        }
    }

    /// A learner that has seen nothing, every threshold q0 and the first expert issued (no
    /// random draw: the population learners of [`DtAci`] start so).
    fn unscored(q0: f64) -> Self {
        Self {
            q: [q0; EXPERTS],
            w: [1.0; EXPERTS],
            expert: 0,
            scored: false,
        }
    }

    /// The issued radius: q0 until the first score, then the current expert's threshold.
    pub fn predict(&self, q0: f64) -> f64 {
        if self.scored { self.q[self.expert] } else { q0 }
    }

    /// Update with a realised score s, using the thresholds from before the update.
    pub fn update(&mut self, s: f64, cfg: &DtAciConfig, rng: &mut impl Rng) {
        self.update_against(s, self.q, cfg, rng);
    }

    /// Update with a realised score s, judging each expert by `judged[k]`, the threshold it is
    /// held to (its current one, or the one it issued with the prediction being scored).
    pub fn update_against(
        &mut self,
        s: f64,
        judged: [f64; EXPERTS],
        cfg: &DtAciConfig,
        rng: &mut impl Rng,
    ) {
        if s.is_finite() {
            self.apply(&Judgement::of(s, judged, cfg), cfg, rng);
        }
    }

    /// One update from a judgement (of one score, or the mean of a batch): each threshold steps
    /// by gamma_k (miss_k - alpha), the weights follow the losses, and the next expert is drawn.
    fn apply(&mut self, j: &Judgement, cfg: &DtAciConfig, rng: &mut impl Rng) {
        let alpha = cfg.alpha;
        let loss = j.loss;
        // Threshold update: q_k <- q_k + gamma_k (1 - alpha) on a miss, q_k - gamma_k alpha on a
        // cover (and the mean of those over a batch).
        for ((q, g), miss) in self.q.iter_mut().zip(cfg.gammas).zip(j.miss) {
            *q += g * (miss - alpha);
        }
        // Exponential weights: w_bar_k = w_k exp(-eta l_k). Subtracting the smallest loss scales
        // every w_bar_k by the same factor, which the normalisation below removes; it keeps the
        // exponentials from underflowing to 0/0 after a huge score.
        let l_min = loss.iter().copied().fold(f64::INFINITY, f64::min);
        let mut w_bar = [0.0; EXPERTS];
        for k in 0..EXPERTS {
            let excess = loss[k] - l_min;
            // exp(0) = 1 for the best expert: skip the call (this loop is the hot spot).
            w_bar[k] = if excess > 0.0 {
                self.w[k] * (-cfg.eta * excess).exp()
            } else {
                self.w[k]
            };
        }
        let sum_bar: f64 = w_bar.iter().sum();
        // w'_k = (1 - sigma) w_bar_k / sum(w_bar) + sigma / M; p = w' / sum(w').
        let m = EXPERTS as f64;
        let mut w_new = [1.0 / m; EXPERTS];
        if sum_bar > 0.0 && sum_bar.is_finite() {
            for k in 0..EXPERTS {
                w_new[k] = (1.0 - cfg.sigma) * w_bar[k] / sum_bar + cfg.sigma / m;
            }
        }
        let sum_new: f64 = w_new.iter().sum();
        // Draw the next expert from the categorical distribution p (not a weighted mean).
        let u = rng.random::<f64>() * sum_new;
        let mut acc = 0.0;
        self.expert = EXPERTS - 1;
        for (k, w) in w_new.iter().enumerate() {
            acc += w;
            if u < acc {
                self.expert = k;
                break;
            }
        }
        self.w = w_new;
        self.scored = true;
    }
}

/// How a score judges each expert: its pinball loss and whether it missed (1) or covered (0);
/// summed over a batch, then divided by its size.
#[derive(Clone, Copy, Debug, Default)]
struct Judgement {
    loss: [f64; EXPERTS],
    miss: [f64; EXPERTS],
}

impl Judgement {
    /// The judgement of score `s` on thresholds `judged`: pinball loss
    /// l_k = alpha u - min(u, 0), u = s - q_k (the reference's), or max(u, 0) - alpha u with
    /// [`DtAciConfig::quantile_loss`]; and a miss where q_k < s.
    fn of(s: f64, judged: [f64; EXPERTS], cfg: &DtAciConfig) -> Self {
        let alpha = cfg.alpha;
        Self {
            loss: judged.map(|q| {
                let u = s - q;
                if cfg.quantile_loss {
                    u.max(0.0) - alpha * u
                } else {
                    alpha * u - u.min(0.0)
                }
            }),
            miss: judged.map(|q| if q < s { 1.0 } else { 0.0 }),
        }
    }

    fn add(&mut self, other: &Self) {
        for k in 0..EXPERTS {
            self.loss[k] += other.loss[k];
            self.miss[k] += other.miss[k];
        }
    }

    fn scaled(&self, by: f64) -> Self {
        Self {
            loss: self.loss.map(|l| l * by),
            miss: self.miss.map(|m| m * by),
        }
    }
}

/// A person's DtACI state: one learner per horizon and the recent predictions to score.
#[derive(Clone, Copy, Debug)]
struct PersonState {
    id: u64,
    learners: [Learner; PRED_STEPS],
    /// `history[i]` = the prediction made `i + 1` steps ago is at `(head + PRED_STEPS - 1 - i) %
    /// PRED_STEPS`; only the last `run` entries are valid.
    history: [[Vector2<f64>; PRED_STEPS]; PRED_STEPS],
    head: usize,
    /// The experts' thresholds for each horizon as issued with `history[slot]`
    /// ([`DtAciConfig::score_issued`]).
    issued: [[[f64; EXPERTS]; PRED_STEPS]; PRED_STEPS],
    /// The population learners' thresholds as they stood when `history[slot]` was predicted
    /// ([`DtAciConfig::population_prior`]).
    population_issued: [[[f64; EXPERTS]; PRED_STEPS]; PRED_STEPS],
    /// The radii issued with `history[slot]` ([`DtAciConfig::calibration_rate`]).
    radii_issued: [[f64; PRED_STEPS]; PRED_STEPS],
    /// Consecutive measured steps whose predictions are in `history` (at most K).
    run: usize,
    seen: bool,
}

/// The DtACI radii of one person for horizons 1..5 (unclipped; the observation and the cost clip
/// them to [0, 1]).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PersonRadii {
    /// The track's identity.
    pub id: u64,
    /// delta_hat_{h,k} for k = 1..5, metres.
    pub radii_m: [f64; PRED_STEPS],
}

/// The radii of one step, in the order of the prediction set they were computed for.
#[derive(Clone, Debug, Default)]
pub struct RadiusSet {
    /// One entry per person of the prediction set.
    pub people: heapless::Vec<PersonRadii, MAX_TRACKS>,
}

/// DtACI for every tracked person (see the module documentation).
#[derive(Clone, Debug)]
pub struct DtAci {
    config: DtAciConfig,
    rng: ChaCha8Rng,
    states: heapless::Vec<PersonState, MAX_TRACKS>,
    /// One learner per horizon fed with every person's scores
    /// ([`DtAciConfig::population_prior`]).
    population: [Learner; PRED_STEPS],
    /// The miscoverage target of each horizon's learners ([`DtAciConfig::calibration_rate`]).
    alpha: [f64; PRED_STEPS],
}

/// The range [`DtAciConfig::calibration_rate`] holds a horizon's target in: wide enough that it
/// is never reached in use (a bound reached would void the long-run coverage), there so that an
/// impossible target cannot run away.
const CALIBRATED_ALPHA: (f64, f64) = (-1.0, 1.0);

impl DtAci {
    /// Validates `config` and seeds the expert-draw RNG with `config.seed`.
    pub fn new(config: &DtAciConfig) -> Result<Self, Error> {
        config.validate()?;
        Ok(Self {
            config: *config,
            rng: ChaCha8Rng::seed_from_u64(config.seed),
            states: heapless::Vec::new(),
            population: config.initial_m.map(Learner::unscored),
            alpha: [config.alpha; PRED_STEPS],
        })
    }

    /// Drops every person's state and the population's (new episode) and reseeds the RNG with
    /// `seed`.
    pub fn reset(&mut self, seed: u64) {
        self.states.clear();
        self.population = self.config.initial_m.map(Learner::unscored);
        self.alpha = [self.config.alpha; PRED_STEPS];
        self.rng = ChaCha8Rng::seed_from_u64(seed);
    }

    /// The learner whose radius person learner `own` issues for horizon index `h`: its own once
    /// scored, else the population's with the prior, else its own (which issues q0).
    fn issuer<'a>(&'a self, own: &'a Learner, h: usize) -> &'a Learner {
        if !own.scored && self.config.population_prior {
            &self.population[h]
        } else {
            own
        }
    }

    /// The learners of person `id`, if it has state.
    pub fn learners(&self, id: u64) -> Option<&[Learner; PRED_STEPS]> {
        self.states.iter().find(|s| s.id == id).map(|s| &s.learners)
    }

    /// One step: scores each measured person's past predictions against its current position
    /// (update first, as the reference), stores the new predictions, then issues the radii.
    pub fn step(&mut self, predictions: &PredictionSet, out: &mut RadiusSet) {
        let cfg = self.config;
        // Each horizon's learners aim at that horizon's target.
        let mut cfgs = [cfg; PRED_STEPS];
        for (c, alpha) in cfgs.iter_mut().zip(self.alpha) {
            c.alpha = alpha;
        }
        // Per horizon: this step's scores outside the radius issued with their prediction, and
        // the number of scores.
        let mut outside = [(0.0, 0_usize); PRED_STEPS];
        for s in self.states.iter_mut() {
            s.seen = false;
        }
        out.people.clear();
        let mut batch = [(Judgement::default(), 0_usize); PRED_STEPS];
        for (n, p) in predictions.people.iter().enumerate() {
            // The tracker lists tracks in birth order, so a person usually sits at the same index
            // as in the last step: try that slot before searching.
            let same_slot = self.states.get(n).filter(|s| s.id == p.id).map(|_| n);
            let idx = match same_slot.or_else(|| self.states.iter().position(|s| s.id == p.id)) {
                Some(i) => Some(i),
                None => {
                    let rng = &mut self.rng;
                    let learners = core::array::from_fn(|h| Learner::new(cfg.initial_m[h], rng));
                    let state = PersonState {
                        id: p.id,
                        learners,
                        history: [[Vector2::zeros(); PRED_STEPS]; PRED_STEPS],
                        issued: [[[0.0; EXPERTS]; PRED_STEPS]; PRED_STEPS],
                        population_issued: [[[0.0; EXPERTS]; PRED_STEPS]; PRED_STEPS],
                        radii_issued: [[0.0; PRED_STEPS]; PRED_STEPS],
                        head: 0,
                        run: 0,
                        seen: false,
                    };
                    self.states.push(state).ok().map(|()| self.states.len() - 1)
                }
            };
            let Some(idx) = idx else {
                // Over capacity: initial radii, no learning.
                let _ = out.people.push(PersonRadii {
                    id: p.id,
                    radii_m: cfg.initial_m,
                });
                continue;
            };
            if self.states[idx].seen {
                // The same id twice in one input: the first entry decides.
                continue;
            }
            self.states[idx].seen = true;
            let measured = p.observed && p.pos.x.is_finite() && p.pos.y.is_finite();
            if measured {
                // Score horizon h against the prediction made h steps ago, only if every
                // step since then was measured (our fix: no score across a visibility gap).
                for h in 1..=self.states[idx].run {
                    let state = &mut self.states[idx];
                    let slot = (state.head + PRED_STEPS - h) % PRED_STEPS;
                    let score = (p.pos - state.history[slot][h - 1]).norm();
                    let cfg_h = &cfgs[h - 1];
                    if score.is_finite() {
                        let miss = score > state.radii_issued[slot][h - 1];
                        outside[h - 1].0 += f64::from(u8::from(miss));
                        outside[h - 1].1 += 1;
                    }
                    let own = &mut state.learners[h - 1];
                    if cfg.population_prior {
                        if !own.scored {
                            *own = self.population[h - 1];
                        }
                        if score.is_finite() {
                            let judged = state.population_issued[slot][h - 1];
                            batch[h - 1].0.add(&Judgement::of(score, judged, cfg_h));
                            batch[h - 1].1 += 1;
                        }
                    }
                    let judged = if cfg.score_issued {
                        state.issued[slot][h - 1]
                    } else {
                        own.q
                    };
                    own.update_against(score, judged, cfg_h, &mut self.rng);
                }
                // The thresholds judged later, kept only where a setting judges by them.
                if cfg.score_issued {
                    let state = &self.states[idx];
                    let issued = core::array::from_fn(|h| self.issuer(&state.learners[h], h).q);
                    let head = state.head;
                    self.states[idx].issued[head] = issued;
                }
                let state = &mut self.states[idx];
                if cfg.population_prior {
                    state.population_issued[state.head] = self.population.map(|l| l.q);
                }
                state.history[state.head] = p.future;
                state.head = (state.head + 1) % PRED_STEPS;
                state.run = (state.run + 1).min(PRED_STEPS);
            } else {
                // A gap: no prediction made before it may be scored after it.
                self.states[idx].run = 0;
            }
            let state = &self.states[idx];
            let radii_m = core::array::from_fn(|h| {
                self.issuer(&state.learners[h], h).predict(cfg.initial_m[h])
            });
            if measured {
                // Issued with the prediction just stored, the newest in `history`.
                let state = &mut self.states[idx];
                state.radii_issued[(state.head + PRED_STEPS - 1) % PRED_STEPS] = radii_m;
            }
            let _ = out.people.push(PersonRadii { id: p.id, radii_m });
        }
        // The population learns once per step from the mean of the step's scores, each judged
        // by the thresholds the population held when its prediction was made: one update per
        // score would step a whole crowd's worth for a single late judgement.
        for ((learner, (sum, n)), cfg_h) in self.population.iter_mut().zip(&batch).zip(&cfgs) {
            if *n > 0 {
                learner.apply(&sum.scaled(1.0 / *n as f64), cfg_h, &mut self.rng);
            }
        }
        // Each horizon's target steps against this step's miscoverage of the issued radii.
        if cfg.calibration_rate > 0.0 {
            for (alpha, (missed, n)) in self.alpha.iter_mut().zip(outside) {
                if n > 0 {
                    let step = cfg.calibration_rate * (cfg.alpha * n as f64 - missed);
                    *alpha = (*alpha + step).clamp(CALIBRATED_ALPHA.0, CALIBRATED_ALPHA.1);
                }
            }
        }
        // A person absent from this step's input has died: drop its state.
        self.states.retain(|s| s.seen);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::predict::PersonPrediction;

    fn person(id: u64, pos: Vector2<f64>, vel: Vector2<f64>, observed: bool) -> PersonPrediction {
        PersonPrediction {
            id,
            pos,
            radius_m: 0.3,
            observed,
            reported: observed,
            future: core::array::from_fn(|k| pos + vel * (0.25 * (k + 1) as f64)),
        }
    }

    #[test]
    fn fresh_person_gets_initial_radii() {
        let mut d = DtAci::new(&DtAciConfig::default()).unwrap();
        let mut set = PredictionSet::default();
        set.people
            .push(person(1, Vector2::zeros(), Vector2::zeros(), true))
            .unwrap();
        let mut out = RadiusSet::default();
        d.step(&set, &mut out);
        assert_eq!(out.people[0].radii_m, [0.1, 0.2, 0.3, 0.4, 0.5]);
    }

    #[test]
    fn threshold_and_loss_follow_d3() {
        let cfg = DtAciConfig::default();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut l = Learner::new(0.1, &mut rng);
        l.update(0.3, &cfg, &mut rng);
        // q < s for every expert: q <- q + gamma (1 - alpha).
        for (q, g) in l.q.iter().zip(cfg.gammas) {
            assert!((q - (0.1 + g * 0.9)).abs() < 1e-12);
        }
        // Equal losses (all q equal): weights stay uniform.
        for w in l.w {
            assert!((w - 1.0 / 3.0).abs() < 1e-12);
        }
        l.update(0.0, &cfg, &mut rng);
        // Now q > s: q <- q - gamma alpha; the expert with the smallest threshold has the smallest
        // loss (1 - alpha) q and gains weight.
        assert!((l.q[0] - (0.1 + 0.05 * 0.9 - 0.05 * 0.1)).abs() < 1e-12);
        assert!(l.w[0] > l.w[1] && l.w[1] > l.w[2]);
        assert!((l.w.iter().sum::<f64>() - 1.0).abs() < 1e-12);
    }

    /// A score between two thresholds: the reference's loss weighs the cover nine times the
    /// miss and favours the expert that missed; the quantile loss favours the one that covered.
    #[test]
    fn quantile_loss_favours_the_expert_that_covers() {
        let favoured = |quantile_loss| {
            let cfg = DtAciConfig {
                quantile_loss,
                ..DtAciConfig::default()
            };
            let mut rng = ChaCha8Rng::seed_from_u64(1);
            let mut l = Learner::new(0.1, &mut rng);
            l.q = [0.1, 0.3, 0.3];
            l.update(0.25, &cfg, &mut rng);
            l.w[0] > l.w[1]
        };
        assert!(favoured(false), "reference: the missing expert gains");
        assert!(!favoured(true), "quantile loss: the covering experts gain");
    }

    #[test]
    fn huge_score_does_not_poison_the_weights() {
        let cfg = DtAciConfig::default();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut l = Learner::new(0.1, &mut rng);
        l.q = [0.0, 5.0, 1e4];
        l.update(1e6, &cfg, &mut rng);
        assert!(l.w.iter().all(|w| w.is_finite() && *w > 0.0));
    }

    /// The settings that calibrate the radius as issued ([`DtAciConfig::calibration_rate`]).
    fn calibrated() -> DtAciConfig {
        DtAciConfig {
            quantile_loss: true,
            population_prior: true,
            calibration_rate: 0.01,
            ..DtAciConfig::default()
        }
    }

    /// A walker whose true motion deviates from the CV prediction by a random-walk velocity:
    /// coverage of the radius issued with each prediction, per horizon, after 500 steps.
    fn walker_coverage(config: DtAciConfig) -> [f64; PRED_STEPS] {
        let mut d = DtAci::new(&config).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut set = PredictionSet::default();
        let mut out = RadiusSet::default();
        let mut pos = Vector2::zeros();
        let mut vel = Vector2::new(1.0, 0.0);
        let mut issued: Vec<[f64; PRED_STEPS]> = Vec::new();
        let mut preds: Vec<[Vector2<f64>; PRED_STEPS]> = Vec::new();
        let mut positions = Vec::new();
        for _ in 0..4000 {
            set.people.clear();
            let p = person(1, pos, vel, true);
            set.people.push(p).unwrap();
            d.step(&set, &mut out);
            issued.push(out.people[0].radii_m);
            preds.push(p.future);
            positions.push(pos);
            // Random-walk velocity: the CV prediction is wrong by a growing amount per horizon.
            vel += Vector2::new(rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5) * 0.4;
            vel = vel.cap_magnitude(1.5);
            pos += vel * 0.25;
        }
        core::array::from_fn(|k| {
            let h = k + 1;
            let (mut covered, mut n) = (0, 0);
            for t in 500..positions.len() - h {
                n += 1;
                if (positions[t + h] - preds[t][k]).norm() <= issued[t][k] {
                    covered += 1;
                }
            }
            covered as f64 / n as f64
        })
    }

    /// The reference's learner covers about 90 %, less at long horizons (the score arrives h
    /// steps after the radius was issued); the calibrated target covers 90 % at every horizon.
    #[test]
    fn coverage_approaches_ninety_percent() {
        let reference = walker_coverage(DtAciConfig::default());
        assert!(
            reference.iter().all(|c| (c - 0.9).abs() < 0.03),
            "{reference:?}"
        );
        assert!(reference[PRED_STEPS - 1] < 0.89, "{reference:?}");
        let calibrated = walker_coverage(calibrated());
        assert!(
            calibrated.iter().all(|c| (c - 0.9).abs() < 0.005),
            "{calibrated:?}"
        );
    }

    /// Decision-time coverage of a stream of short tracks: `PEOPLE` walkers at once, each track
    /// living `LIFE` steps before a new identity takes its place (a new person or an ID switch),
    /// the walkers' noise scale jumping from 0.05 to 0.2 m per step halfway. Each radius is
    /// scored as issued with its prediction, against the position h steps later.
    fn short_track_coverage(config: DtAciConfig) -> [f64; PRED_STEPS] {
        const PEOPLE: usize = 5;
        const LIFE: usize = 12;
        const STEPS: usize = 6000;
        let mut d = DtAci::new(&config).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let mut set = PredictionSet::default();
        let mut out = RadiusSet::default();
        let vel = Vector2::new(1.0, 0.0);
        let mut pos = [Vector2::<f64>::zeros(); PEOPLE];
        let mut issued = Vec::new();
        for t in 0..STEPS {
            set.people.clear();
            for (i, p) in pos.iter().enumerate() {
                // Staggered lives: walker i's track number changes every LIFE steps.
                let id = ((t + i * LIFE / PEOPLE) / LIFE * PEOPLE + i) as u64;
                set.people.push(person(id, *p, vel, true)).unwrap();
            }
            d.step(&set, &mut out);
            issued.push((pos, set.people.clone(), out.people.clone()));
            let scale = if t < STEPS / 2 { 0.05 } else { 0.2 };
            for p in pos.iter_mut() {
                let noise = Vector2::new(rng.random::<f64>() - 0.5, rng.random::<f64>() - 0.5);
                *p += vel * 0.25 + noise * (2.0 * scale);
            }
        }
        core::array::from_fn(|k| {
            let (mut covered, mut n) = (0, 0);
            for t in 200..STEPS - PRED_STEPS {
                let (_, preds, radii) = &issued[t];
                let later = &issued[t + k + 1].0;
                for (i, (p, r)) in preds.iter().zip(radii).enumerate() {
                    n += 1;
                    if (later[i] - p.future[k]).norm() <= r.radii_m[k] {
                        covered += 1;
                    }
                }
            }
            covered as f64 / n as f64
        })
    }

    #[test]
    fn the_population_prior_covers_short_tracks() {
        let prior = short_track_coverage(DtAciConfig {
            population_prior: true,
            ..DtAciConfig::default()
        });
        for (h, c) in prior.iter().enumerate() {
            assert!(
                (c - 0.9).abs() <= 0.02,
                "prior, horizon {}: {prior:?}",
                h + 1
            );
        }
        let calibrated = short_track_coverage(calibrated());
        assert!(
            calibrated.iter().all(|c| (c - 0.9).abs() <= 0.02),
            "calibrated: {calibrated:?}"
        );
        // Each track starting afresh never adapts within its life.
        let restart = short_track_coverage(DtAciConfig::default());
        assert!(
            restart.iter().any(|c| (c - 0.9).abs() > 0.02),
            "per-track restart: {restart:?}"
        );
    }

    #[test]
    fn gap_stops_scoring_and_absence_drops_state() {
        let mut d = DtAci::new(&DtAciConfig::default()).unwrap();
        let mut set = PredictionSet::default();
        let mut out = RadiusSet::default();
        let step = |d: &mut DtAci, set: &mut PredictionSet, out: &mut RadiusSet, observed: bool| {
            set.people.clear();
            set.people
                .push(person(1, Vector2::zeros(), Vector2::zeros(), observed))
                .unwrap();
            d.step(set, out);
        };
        step(&mut d, &mut set, &mut out, true);
        step(&mut d, &mut set, &mut out, true);
        assert!(d.learners(1).unwrap()[0].scored && !d.learners(1).unwrap()[1].scored);
        step(&mut d, &mut set, &mut out, false);
        step(&mut d, &mut set, &mut out, true);
        // After the gap only one measured step exists: horizon 2 still unscored.
        assert!(!d.learners(1).unwrap()[1].scored);
        step(&mut d, &mut set, &mut out, true);
        assert!(
            !d.learners(1).unwrap()[1].scored,
            "needs predictions from 2 measured steps after the gap"
        );
        step(&mut d, &mut set, &mut out, true);
        assert!(d.learners(1).unwrap()[1].scored);
        set.people.clear();
        d.step(&set, &mut out);
        assert!(d.learners(1).is_none(), "state dropped when the track dies");
    }

    #[test]
    fn same_seed_same_radii() {
        let run = || {
            let mut d = DtAci::new(&DtAciConfig {
                seed: 9,
                ..Default::default()
            })
            .unwrap();
            let mut set = PredictionSet::default();
            let mut out = RadiusSet::default();
            let mut trace = Vec::new();
            for k in 0..50 {
                set.people.clear();
                let pos = Vector2::new((k as f64 * 0.7).sin(), 0.0);
                set.people
                    .push(person(1, pos, Vector2::new(0.5, 0.0), true))
                    .unwrap();
                d.step(&set, &mut out);
                trace.push(out.people[0].radii_m);
            }
            trace
        };
        assert_eq!(run(), run());
    }
}

#[cfg(test)]
mod properties {
    use proptest::prelude::*;
    use rand::SeedableRng;

    use super::*;

    proptest! {
        /// After any sequence of scores the weights stay a mixture (positive, at least sigma / M,
        /// summing to 1), the expert is valid and each threshold moved by at most gamma per update.
        #[test]
        fn weights_stay_a_distribution(scores in prop::collection::vec(prop_oneof![0.0f64..3.0, Just(1e6), Just(f64::NAN)], 1..200), seed in 0u64..1000) {
            let cfg = DtAciConfig::default();
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut l = Learner::new(0.3, &mut rng);
            for s in scores {
                let before = l.q;
                l.update(s, &cfg, &mut rng);
                prop_assert!(l.expert < EXPERTS);
                prop_assert!((l.w.iter().sum::<f64>() - 1.0).abs() < 1e-9 || !l.scored);
                for (k, w) in l.w.iter().enumerate() {
                    prop_assert!(w.is_finite() && (!l.scored || *w >= cfg.sigma / EXPERTS as f64 - 1e-12), "w[{k}] = {w}");
                    prop_assert!((l.q[k] - before[k]).abs() <= cfg.gammas[k] + 1e-12);
                }
            }
        }
    }
}
