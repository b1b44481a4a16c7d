//! The exported ONNX file, run by tract, equals the burn network on random observations, the GRU
//! state included over 20 steps (max abs diff <= 1e-5).

use burn::tensor::{Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sonic_models::observation::{
    DETECTED_OFFSET, HUMAN_FEATURES, HUMANS_OFFSET, MAX_HUMANS, OBS_LEN, Observation,
};
use sonic_models::policy::{OnnxPolicy, PolicyInput, PolicyOutput};
use sonic_train::net::NetConfig;
use sonic_train::{TrainConfig, Trainer, export_policy};

fn random_observation(rng: &mut ChaCha8Rng) -> (Observation, [f32; OBS_LEN]) {
    let mut o = Observation::default();
    for v in o.robot.iter_mut() {
        *v = rng.random_range(-6.0..6.0);
    }
    let n = rng.random_range(1..=MAX_HUMANS);
    for (i, row) in o.humans.iter_mut().enumerate() {
        if i < n {
            for v in row[..12].iter_mut() {
                *v = rng.random_range(-5.0..5.0);
            }
            for v in row[12..].iter_mut() {
                *v = rng.random_range(0.0..1.0);
            }
        }
    }
    o.detected_human_num = n as f32;
    let flat = o.as_flat();
    assert_eq!(flat[DETECTED_OFFSET], n as f32);
    assert_eq!(HUMANS_OFFSET + MAX_HUMANS * HUMAN_FEATURES, DETECTED_OFFSET);
    (o, flat)
}

fn round_trip(preset: &str) {
    let mut cfg = TrainConfig {
        net: NetConfig::preset(preset).unwrap(),
        preset: preset.into(),
        ..TrainConfig::default()
    };
    cfg.ppo.num_envs = 2;
    cfg.ppo.minibatches = 1;
    let trainer = Trainer::new(&cfg).unwrap();
    let path =
        std::env::temp_dir().join(format!("sonic-export-{preset}-{}.onnx", std::process::id()));
    export_policy(&trainer, &path).unwrap();
    let mut tract = OnnxPolicy::load(&path).unwrap();
    assert_eq!(tract.metadata().preset, preset);
    assert_eq!(tract.metadata().variant, "sonic");
    assert_eq!(tract.metadata().hidden, cfg.net.gru);
    let net = trainer.actor_critic().clone();
    let device = Device::flex();
    let net = burn::module::Module::valid(&net);
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut h = Tensor::<2>::zeros([1, cfg.net.gru], &device);
    let mut worst: f32 = 0.0;
    for step in 0..20 {
        let (obs, flat) = random_observation(&mut rng);
        let o = Tensor::<2>::from_data(TensorData::new(flat.to_vec(), [1, OBS_LEN]), &device);
        let (mean, h_next) = net.act(&cfg.net, o, h);
        h = h_next;
        let mean: Vec<f32> = mean.into_data().try_to_vec().unwrap();
        let hb: Vec<f32> = h.clone().into_data().try_to_vec().unwrap();
        let mut out = PolicyOutput::default();
        tract
            .step(
                &PolicyInput {
                    observation: &obs,
                    episode_start: step == 0,
                },
                &mut out,
            )
            .unwrap();
        for (a, b) in out.action.iter().zip(&mean) {
            worst = worst.max((a - b).abs());
        }
        for (a, b) in tract.hidden().iter().zip(&hb) {
            worst = worst.max((a - b).abs());
        }
    }
    let _ = std::fs::remove_file(&path);
    assert!(worst <= 1e-5, "{preset}: max abs diff {worst}");
}

#[test]
fn tract_equals_burn_compact() {
    round_trip("compact");
}

#[test]
fn tract_equals_burn_paper() {
    round_trip("paper");
}

#[test]
fn wrong_layout_version_is_refused() {
    let cfg = TrainConfig::default();
    let trainer = Trainer::new(&TrainConfig {
        ppo: sonic_train::config::PpoConfig {
            num_envs: 2,
            minibatches: 1,
            ..cfg.ppo.clone()
        },
        ..cfg
    })
    .unwrap();
    let mut model = sonic_train::export::onnx_model(
        trainer.actor_critic(),
        &trainer.config().net,
        &sonic_train::export::ExportInfo {
            config: trainer.config(),
            steps: 0,
        },
    )
    .unwrap();
    for e in model.metadata_props.iter_mut() {
        if e.key == sonic_models::policy::keys::LAYOUT_VERSION {
            e.value = "999".into();
        }
    }
    let path = std::env::temp_dir().join(format!("sonic-export-v999-{}.onnx", std::process::id()));
    std::fs::write(&path, prost::Message::encode_to_vec(&model)).unwrap();
    let err = OnnxPolicy::load(&path).unwrap_err();
    let _ = std::fs::remove_file(&path);
    assert!(err.to_string().contains("sonic.layout_version"), "{err}");
}
