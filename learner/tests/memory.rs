//! Training must run in constant memory: nothing may keep a step's computation graph alive.
//! (Its own test binary, so no other test shares the process whose RSS it reads.)

use candle_core::{DType, Device};
use gyro_learner::flow::{bc_loss_sampled, FlowConfig, FlowPolicy};
use gyro_learner::optim::{clip_grad_norm, Adam, AdamConfig};
use gyro_learner::params::ParamStore;
use gyro_learner::rng::{seeded, uniform};

fn rss_mib() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let l = s.lines().find(|l| l.starts_with("VmRSS:"))?;
    Some(l.split_whitespace().nth(1)?.parse::<f64>().ok()? / 1024.0)
}

#[test]
fn adam_steps_do_not_accumulate_memory() {
    let mut rng = seeded(1);
    let mut store = ParamStore::cpu_f32();
    let cfg = FlowConfig {
        hidden: vec![64, 64],
        ..FlowConfig::default()
    };
    let policy = FlowPolicy::new(&mut store, "v", &cfg, &mut rng).unwrap();
    let mut adam = Adam::new(&store, AdamConfig::default()).unwrap();
    let s = uniform(&mut rng, -1.0, 1.0, (256, 9), DType::F32, &Device::Cpu).unwrap();
    let a = uniform(&mut rng, -1.0, 1.0, (256, 2), DType::F32, &Device::Cpu).unwrap();
    let mut step = |n: usize| {
        for _ in 0..n {
            let loss = bc_loss_sampled(&policy.net().weights(), &s, &a, &mut rng).unwrap();
            let mut grads = loss.backward().unwrap();
            clip_grad_norm(&mut grads, &store, 0.1).unwrap();
            adam.step(&grads).unwrap();
        }
    };
    step(50); // allocator warm-up
    let Some(before) = rss_mib() else { return };
    step(400);
    let growth = rss_mib().unwrap() - before;
    // Retaining each step's graph costs ≈ 0.6 MiB per step here (≈ 250 MiB over 400 steps).
    assert!(growth < 40.0, "RSS grew by {growth:.0} MiB over 400 steps");
}
