//! End-to-end checks of the trainer: a tiny run moves its losses and lambda the right way, and a
//! resumed run equals an uninterrupted one.

use sonic_train::config::{Expert, FinetunePhase, HandoverPhase, ImitationConfig, PhasesConfig};
use sonic_train::net::NetConfig;
use sonic_train::{TrainConfig, Trainer, Variant};
use sonicd::train_env::StackConfig;

/// A small world and network so that a few updates take seconds.
fn tiny() -> TrainConfig {
    let mut cfg = TrainConfig {
        net: NetConfig {
            robot: 16,
            embed1: 16,
            embed2: 16,
            heads: 2,
            spatial: 16,
            hr: 8,
            enc: 8,
            gru: 16,
            out: 16,
            mlp: 16,
        },
        preset: "tiny".into(),
        ..TrainConfig::default()
    };
    cfg.env.world.humans.count = 5;
    cfg.env.world.arena_half_m = 3.0;
    cfg.env.world.robot.min_start_goal_m = 3.0;
    cfg.env.world.timeout_s = 10.0;
    cfg.ppo.num_envs = 4;
    cfg.ppo.rollout_len = 16;
    cfg.ppo.minibatches = 2;
    cfg.ppo.epochs = 4;
    cfg.ppo.lr = 1e-3;
    cfg.ppo.cost_lr = 1e-3;
    cfg.lagrange.lr = 0.05;
    cfg.checkpoint_every = 1;
    // PPO-Lagrangian alone here; the expert has its own test.
    cfg.imitation = ImitationConfig::default();
    cfg
}

#[test]
fn imitation_pulls_the_mean_towards_the_expert_then_stops() {
    let mut cfg = tiny();
    let steps_per_update = cfg.steps_per_update();
    cfg.imitation = ImitationConfig {
        expert: Expert::Orca,
        coef: 10.0,
        decay_steps: 10 * steps_per_update,
        // States near people weigh more (the weights reach the learner).
        near_weight: 2.0,
        near_m: 1.0,
        // ORCA has no second choice: its label comes twice.
        second_choice_steps: 1.0,
    };
    let mut t = Trainer::new(&cfg).unwrap();
    let rows: Vec<_> = (0..12).map(|_| t.update().unwrap()).collect();
    // On each update's own data, the last epoch imitates the expert better than the first.
    let (first, last): (f64, f64) = rows[..10]
        .iter()
        .map(|r| (r.imitation_fit[0], r.imitation_fit[1]))
        .fold((0.0, 0.0), |(a, b), (x, y)| (a + x, b + y));
    assert!(first > 0.0, "the expert labels the visited states");
    assert!(
        last < 0.9 * first,
        "imitation loss, first epochs {first}, last {last}"
    );
    let fitted = rows[..10]
        .iter()
        .filter(|r| r.imitation_fit[1] < r.imitation_fit[0])
        .count();
    assert!(fitted >= 9, "imitation loss fell in {fitted} of 10 updates");
    // The weight is 0 from decay_steps on: no labels, no loss.
    assert_eq!(rows[10].imitation_loss, 0.0);
    assert_eq!(rows[11].imitation_loss, 0.0);
}

#[test]
fn tiny_run_moves_losses_and_lambda_the_right_way() {
    // Cost limit 0: every intrusion is a violation, so lambda must rise from 0.1.
    let mut cfg = tiny();
    cfg.lagrange.cost_limit = 0.0;
    let mut t = Trainer::new(&cfg).unwrap();
    let mut rows = Vec::new();
    for _ in 0..12 {
        rows.push(t.update().unwrap());
    }
    assert!(
        rows.iter()
            .all(|r| r.policy_loss.is_finite() && r.value_loss.is_finite())
    );
    assert!(
        t.recent_episodes().len() > 3,
        "episodes finish in the tiny world"
    );
    let first = rows.iter().find(|r| r.episodes > 0).unwrap().lambda;
    assert!(t.lambda() > first, "lambda rose: {first} -> {}", t.lambda());
    // On each update's own data, later epochs fit better: summed over the updates, the last
    // epoch's value and cost value losses are below the first's, and the clipped surrogate (the
    // policy loss) goes down from about 0.
    for k in 0..3 {
        let first: f64 = rows.iter().map(|r| r.first_epoch[k]).sum();
        let last: f64 = rows.iter().map(|r| r.last_epoch[k]).sum();
        assert!(
            last < first,
            "loss {k}: first epochs {first}, last epochs {last}"
        );
    }
    let improved = rows
        .iter()
        .filter(|r| r.last_epoch[0] < r.first_epoch[0])
        .count();
    assert!(
        improved >= 10,
        "policy loss fell in {improved} of 12 updates"
    );

    // A limit nobody reaches: lambda falls and is projected at 0, never below.
    let mut cfg = tiny();
    cfg.lagrange.cost_limit = 1e5;
    cfg.lagrange.lr = 0.1;
    let mut t = Trainer::new(&cfg).unwrap();
    for _ in 0..6 {
        t.update().unwrap();
    }
    assert_eq!(t.lambda(), 0.0);

    // Unconstrained variants keep lambda at 0.
    let mut cfg = tiny();
    cfg.variant = Variant::RlAci;
    let mut t = Trainer::new(&cfg).unwrap();
    t.update().unwrap();
    assert_eq!(t.lambda(), 0.0);
}

/// Runs `cfg` for 4 updates straight, and for 2, saved to `dir`, resumed and 2 more: the two
/// must be equal bit for bit. Returns the straight run's rows and trainer; `dir` keeps the
/// checkpoint after 2 updates.
fn resume_after_two_updates_equals_four(
    cfg: &TrainConfig,
    dir: &std::path::Path,
) -> (Vec<sonic_train::trainer::CurveRow>, Trainer) {
    let mut straight = Trainer::new(cfg).unwrap();
    let rows = (0..4).map(|_| straight.update().unwrap()).collect();
    let mut first = Trainer::new(cfg).unwrap();
    for _ in 0..2 {
        first.update().unwrap();
    }
    first.save(dir).unwrap();
    drop(first);
    let mut resumed = Trainer::resume(dir).unwrap();
    assert_eq!(resumed.updates_done(), 2);
    for _ in 0..2 {
        resumed.update().unwrap();
    }
    assert_eq!(resumed.actor_params(), straight.actor_params());
    assert_eq!(resumed.cost_params(), straight.cost_params());
    assert_eq!(resumed.lambda(), straight.lambda());
    assert_eq!(resumed.steps_done(), straight.steps_done());
    (rows, straight)
}

#[test]
fn resume_equals_uninterrupted() {
    let dir = std::env::temp_dir().join(format!("sonic-train-resume-{}", std::process::id()));
    resume_after_two_updates_equals_four(&tiny(), &dir);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_run_hands_over_from_imitation_once_then_finetunes_and_a_resume_across_equals_uninterrupted() {
    let mut cfg = tiny();
    let per = cfg.steps_per_update();
    cfg.total_steps = 4 * per;
    cfg.imitation = ImitationConfig {
        expert: Expert::Orca,
        coef: 10.0,
        decay_steps: u64::MAX,
        ..ImitationConfig::default()
    };
    cfg.phases = PhasesConfig {
        handover: HandoverPhase {
            start_steps: 2 * per,
            imitation_coef: 1.0,
        },
        finetune: FinetunePhase {
            start_steps: 3 * per,
            ppo_epochs: 1,
            ..FinetunePhase::default()
        },
    };
    let dir = std::env::temp_dir().join(format!("sonic-train-handover-{}", std::process::id()));
    // The actor-critic's Adam steps, as the checkpoint in `dir` records them. (Not parsed as a
    // toml::Table: the RNG states hold integers above i64's range.)
    let adam_steps = || -> u64 {
        let text = std::fs::read_to_string(dir.join("checkpoint.toml")).unwrap();
        let line = text
            .lines()
            .find(|l| l.starts_with("ac_adam_t = "))
            .unwrap();
        line["ac_adam_t = ".len()..].parse().unwrap()
    };
    let per_update = (cfg.ppo.epochs * cfg.ppo.minibatches) as u64;
    // The fine-tune phase's update runs one epoch.
    let finetuned = cfg.ppo.minibatches as u64;
    assert!(cfg.ppo.epochs > 1);
    let (rows, straight) = resume_after_two_updates_equals_four(&cfg, &dir);
    assert_eq!(adam_steps(), 2 * per_update);
    assert!(rows[..3].iter().all(|r| r.imitation_loss > 0.0));
    assert_eq!(rows[3].imitation_loss, 0.0);
    // The actor-critic's Adam restarted at the handover, not at the fine-tune phase: two updates
    // of steps since, the second one epoch's.
    straight.save(&dir).unwrap();
    assert_eq!(adam_steps(), per_update + finetuned);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_finetune_phase_can_charge_intrusions_further_ahead_and_draw_its_own_episodes() {
    let mut base = tiny();
    let per = base.steps_per_update();
    base.total_steps = 4 * per;
    base.phases.finetune.start_steps = per;
    let run = |cfg: &TrainConfig| -> Vec<Vec<f32>> {
        let mut t = Trainer::new(cfg).unwrap();
        (0..4)
            .map(|_| {
                t.update().unwrap();
                t.actor_params().concat()
            })
            .collect()
    };
    let plain = run(&base);
    assert_eq!(base.env.perception.cost.considered_steps, 2);
    let mut further = base.clone();
    further.phases.finetune.cost_steps = Some(5);
    let mut other = base.clone();
    other.phases.finetune.seed = Some(base.seed + 1);
    let mut same = base.clone();
    same.phases.finetune.seed = Some(base.seed);
    // The first update is before the fine-tune phase: the same episodes and costs, the same
    // weights. After it, the costs look 5 steps ahead, or new episodes come from the phase's seed.
    for cfg in [&further, &other] {
        let after = run(cfg);
        assert_eq!(after[0], plain[0]);
        assert_ne!(after[3], plain[3]);
    }
    assert_eq!(run(&same), plain);
}

#[test]
fn the_exported_policy_averages_the_last_updates_across_a_resume_and_an_extension() {
    let mut cfg = tiny();
    cfg.total_steps = 4 * cfg.steps_per_update();
    cfg.average_updates = 2;
    // A constant learning rate, so that an extended run can equal a longer one.
    cfg.ppo.lr_final = None;
    let mut t = Trainer::new(&cfg).unwrap();
    let mut after = Vec::new();
    for _ in 0..4 {
        t.update().unwrap();
        after.push(t.actor_params().to_vec());
    }
    // Before the window the export is the current network; in it, the mean of updates 3 and 4.
    let flat = |net: &sonic_train::net::ActorCritic| -> Vec<Vec<f32>> {
        sonic_train::net::flatten(net)
            .into_iter()
            .map(|p| p.values)
            .collect()
    };
    let mean: Vec<Vec<f32>> = after[2]
        .iter()
        .zip(&after[3])
        .map(|(a, b)| a.iter().zip(b).map(|(a, b)| (a + b) / 2.0).collect())
        .collect();
    let exported = flat(&t.policy_net());
    for (e, m) in exported.iter().flatten().zip(mean.iter().flatten()) {
        assert!((e - m).abs() <= 1e-6 * m.abs().max(1.0), "{e} against {m}");
    }
    assert_ne!(exported, after[3]);
    // Saved inside the window and resumed, the run exports the same average.
    let dir = std::env::temp_dir().join(format!("sonic-train-average-{}", std::process::id()));
    let mut first = Trainer::new(&cfg).unwrap();
    for _ in 0..3 {
        first.update().unwrap();
    }
    assert_eq!(flat(&first.policy_net()), after[2]);
    first.save(&dir).unwrap();
    let mut resumed = Trainer::resume(&dir).unwrap();
    resumed.update().unwrap();
    assert_eq!(flat(&resumed.policy_net()), exported);
    // Extended by two updates after its end, the run exports what a straight run of six does;
    // by one, its window would hold an update of the old one and the new length is refused.
    let per = cfg.steps_per_update();
    resumed.save(&dir).unwrap();
    let mut extended = Trainer::resume(&dir).unwrap();
    let err = extended.set_total_steps(5 * per).unwrap_err().to_string();
    assert!(err.contains("total_steps"), "{err}");
    extended.set_total_steps(6 * per).unwrap();
    let mut six = cfg.clone();
    six.total_steps = 6 * per;
    let mut straight = Trainer::new(&six).unwrap();
    for _ in 0..6 {
        straight.update().unwrap();
    }
    for _ in 0..2 {
        extended.update().unwrap();
    }
    assert_eq!(flat(&extended.policy_net()), flat(&straight.policy_net()));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn same_config_same_run_whatever_the_thread_count() {
    let mut stack = tiny();
    stack.stack = StackConfig {
        dynamics: true,
        perception: true,
        person_stop: true,
        ..StackConfig::default()
    };
    for cfg in [tiny(), stack] {
        same_run_on_one_and_two_threads(&cfg);
    }
}

/// Two updates of `cfg` on one and on two threads give the same weights.
fn same_run_on_one_and_two_threads(cfg: &TrainConfig) {
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut t = Trainer::new(cfg).unwrap();
            t.update().unwrap();
            t.update().unwrap();
            t.actor_params().to_vec()
        })
    };
    assert_eq!(run(1), run(2), "stack: {:?}", cfg.stack);
}

#[test]
fn every_switch_off_is_the_exact_state_run_bit_for_bit() {
    let mut off = tiny();
    off.stack = StackConfig {
        dynamics: false,
        perception: false,
        person_stop: false,
        ..StackConfig::default()
    };
    let mut stack = tiny();
    stack.stack.dynamics = true;
    let weights = |cfg: &TrainConfig| {
        let mut t = Trainer::new(cfg).unwrap();
        t.update().unwrap();
        t.actor_params().to_vec()
    };
    let exact = weights(&tiny());
    assert_eq!(weights(&off), exact);
    assert_ne!(
        weights(&stack),
        exact,
        "the dynamics switch changes the run"
    );
}

#[test]
fn a_run_started_from_a_checkpoint_keeps_its_weights_and_only_its_weights() {
    let cfg = tiny();
    let dir = std::env::temp_dir().join(format!("sonic-train-init-{}", std::process::id()));
    let mut first = Trainer::new(&cfg).unwrap();
    first.update().unwrap();
    first.save(&dir).unwrap();
    // A new config (another seed, learning rate and expert) over the same network.
    let mut tuned = cfg.clone();
    tuned.seed += 1;
    tuned.ppo.lr = 1e-4;
    tuned.imitation.expert = Expert::Orca;
    let started = Trainer::init_from(&tuned, &dir).unwrap();
    assert_eq!(started.actor_params(), first.actor_params());
    assert_eq!(started.cost_params(), first.cost_params());
    assert_eq!(started.updates_done(), 0);
    assert_eq!(started.steps_done(), 0);
    assert_ne!(
        Trainer::new(&tuned).unwrap().actor_params(),
        first.actor_params()
    );
    // Another network cannot start from it.
    let mut wider = tuned.clone();
    wider.net.mlp = 32;
    let err = Trainer::init_from(&wider, &dir).err().unwrap().to_string();
    assert!(err.contains("network config"), "{err}");
    // A run that averages its last updates exports the mean, and a fine-tune starts from it.
    let mut averaged = cfg.clone();
    averaged.total_steps = 2 * (cfg.ppo.num_envs * cfg.ppo.rollout_len) as u64;
    averaged.average_updates = 2;
    let mut run = Trainer::new(&averaged).unwrap();
    run.update().unwrap();
    let after_first = run.actor_params().to_vec();
    run.update().unwrap();
    run.save(&dir).unwrap();
    let mean: Vec<Vec<f32>> = after_first
        .iter()
        .zip(run.actor_params())
        .map(|(a, b)| a.iter().zip(b).map(|(a, b)| (a + b) / 2.0).collect())
        .collect();
    let started = Trainer::init_from(&tuned, &dir).unwrap();
    assert_eq!(started.actor_params(), &mean[..]);
    assert_ne!(started.actor_params(), run.actor_params());
    let _ = std::fs::remove_dir_all(&dir);
}
