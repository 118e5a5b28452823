//! FQL — flow Q-learning (spec §6): a one-step policy μ(s, z) distilled from the BC flow while
//! maximizing Q, with the flow-policy family's critic ensemble and pessimistic target (spec §0).
//!
//! One update on (s, a, r, s′, terminal):
//! 1. critic: a′ = clip(μ(s′, z′)), z′ ~ N(0, I); y = r + γ(1 − terminal)·agg_e Q̄_e(s′, a′);
//!    L_Q = Σ_e mean (Q_e(s, a) − y)²;
//! 2. BC: L_BC on v_ψ (flow matching, spec §1);
//! 3. actor: L_μ = α·mean ‖μ(s, z) − sg(ODE_{v_ψ}(s, z))‖² − mean_e Q_e(s, clip(μ(s, z))), the
//!    critic's weights held fixed (gradient into μ only);
//! 4. one backward of L_Q + L_BC + L_μ, one Adam step per network (each network's loss reaches
//!    only its own parameters), Polyak update of Q̄.
//!
//! Acting: a = clip(μ(s, z)) with z ~ N(0, I) from the caller's RNG while exploring, z = 0 for
//! evaluation (a deterministic function of s).

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use super::kit::{scalar, td_loss, TdInputs};
use super::registry::AlgoConfig;
use crate::algo::{act_with_noise, Algorithm, Metric, Noise};
use crate::error::{ensure, invalid, Context, Result};
use crate::export::{ExportedPolicy, Network, PolicyGraph};
use crate::flow::{bc_loss_sampled, clip_action, sample_actions, FlowConfig, FlowPolicy};
use crate::nn::{Activation, Aggregate, Mlp, MlpConfig};
use crate::optim::{clip_grad_norm, polyak_update, Adam, AdamConfig};
use crate::params::ParamStore;
use crate::replay::Batch;
use crate::rng::{normal, RunRng};

/// FQL hyperparameters. Networks as the QAM/TRQAM defaults (256×3 GELU flow and one-step policy,
/// 2 LayerNorm critics, mean − ½·std target, γ 0.995); α = 10 weights the distillation term
/// (the FQL paper tunes α per task in 3–300; 10 keeps μ near the data's flow at the gyroscope's
/// reward scale, where |Q| is O(10–100)).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct FqlConfig {
    pub hidden: Vec<usize>,
    pub critic_hidden: Vec<usize>,
    pub critic_layer_norm: bool,
    pub critics: usize,
    pub aggregate: Aggregate,
    pub rho: f64,
    pub discount: f64,
    pub tau: f64,
    pub lr: f64,
    pub grad_clip: f64,
    /// α_fql, the weight of ‖μ − ODE_{v_ψ}‖².
    pub alpha: f64,
    /// K of the BC flow's sampler.
    pub flow_steps: usize,
}

impl Default for FqlConfig {
    fn default() -> Self {
        FqlConfig {
            hidden: vec![256, 256, 256],
            critic_hidden: vec![256, 256, 256],
            critic_layer_norm: true,
            critics: 2,
            aggregate: Aggregate::MeanStd,
            rho: 0.5,
            discount: 0.995,
            tau: 0.005,
            lr: 3e-4,
            grad_clip: 1.0,
            alpha: 10.0,
            flow_steps: 10,
        }
    }
}

impl FqlConfig {
    pub fn validate(&self) -> Result<()> {
        ensure!(self.critics >= 1, "critics must be ≥ 1");
        ensure!(
            self.alpha.is_finite() && self.alpha >= 0.0,
            "alpha must be ≥ 0"
        );
        ensure!(
            (0.0..1.0).contains(&self.discount),
            "discount must be in [0, 1)"
        );
        ensure!(self.tau > 0.0 && self.tau <= 1.0, "tau must be in (0, 1]");
        ensure!(self.lr.is_finite() && self.lr > 0.0, "lr must be > 0");
        ensure!(self.rho.is_finite() && self.rho >= 0.0, "rho must be ≥ 0");
        ensure!(
            self.grad_clip.is_finite() && self.grad_clip >= 0.0,
            "grad_clip must be ≥ 0"
        );
        self.flow_config().validate()
    }

    fn flow_config(&self) -> FlowConfig {
        FlowConfig {
            hidden: self.hidden.clone(),
            steps: self.flow_steps,
            ..FlowConfig::default()
        }
    }
}

const OBS: usize = gyro_sim::OBS_DIM;
const ACT: usize = gyro_sim::ACT_DIM;

pub struct Fql {
    config: FqlConfig,
    critic_store: ParamStore,
    critic: Mlp,
    target_store: ParamStore,
    target: Mlp,
    bc_store: ParamStore,
    bc: FlowPolicy,
    actor_store: ParamStore,
    actor: Mlp,
    adam_critic: Adam,
    adam_bc: Adam,
    adam_actor: Adam,
    updates: u64,
}

impl Fql {
    pub fn new(config: FqlConfig, rng: &mut RunRng) -> Result<Fql> {
        config.validate()?;
        let mut critic_store = ParamStore::cpu_f32();
        let critic_cfg = MlpConfig::new(OBS + ACT, &config.critic_hidden, 1)
            .with_activation(Activation::Gelu)
            .with_layer_norm(config.critic_layer_norm);
        let critic = Mlp::new_ensemble(
            &mut critic_store,
            "critic",
            &critic_cfg,
            config.critics,
            rng,
        )?;
        let target_store = critic_store.deep_copy()?;
        let target = critic.bind(&target_store)?;
        let mut bc_store = ParamStore::cpu_f32();
        let bc = FlowPolicy::new(&mut bc_store, "flow", &config.flow_config(), rng)?;
        let mut actor_store = ParamStore::cpu_f32();
        let actor_cfg =
            MlpConfig::new(OBS + ACT, &config.hidden, ACT).with_activation(Activation::Gelu);
        let actor = Mlp::new(&mut actor_store, "actor", &actor_cfg, rng)?;
        let adam = |s: &ParamStore| {
            Adam::new(
                s,
                AdamConfig {
                    lr: config.lr,
                    ..AdamConfig::default()
                },
            )
        };
        Ok(Fql {
            adam_critic: adam(&critic_store)?,
            adam_bc: adam(&bc_store)?,
            adam_actor: adam(&actor_store)?,
            config,
            critic_store,
            critic,
            target_store,
            target,
            bc_store,
            bc,
            actor_store,
            actor,
            updates: 0,
        })
    }

    /// clip(μ(s, z)) through detached weights (no gradient).
    fn act_tensor(&self, s: &Tensor, z: &Tensor) -> Result<Tensor> {
        clip_action(&self.actor.detached().forward_cat(&[s, z])?)
    }

    fn stores(&self) -> [(&'static str, &ParamStore, &Adam); 3] {
        [
            ("critic", &self.critic_store, &self.adam_critic),
            ("flow", &self.bc_store, &self.adam_bc),
            ("actor", &self.actor_store, &self.adam_actor),
        ]
    }
}

impl Algorithm for Fql {
    fn name(&self) -> &'static str {
        "fql"
    }

    fn update(&mut self, batch: &Batch, rng: &mut RunRng) -> Result<Vec<Metric>> {
        let c = self.config.clone();
        let (s, a, r) = (&batch.observations, &batch.actions, &batch.rewards);
        let (s2, done) = (&batch.next_observations, &batch.terminals);
        let b = batch.len();
        ensure!(b > 0, "empty batch");
        // 1. critic
        let z2 = normal(rng, (b, ACT), DType::F32, &Device::Cpu)?;
        let a2 = self.act_tensor(s2, &z2)?;
        let (critic_loss, q_mean) = td_loss(
            &self.critic,
            &self.target,
            TdInputs {
                s,
                a,
                r,
                done,
                s2,
                a2: &a2,
            },
            c.aggregate,
            c.rho,
            c.discount,
        )?;
        // 2. BC
        let bc_loss = bc_loss_sampled(&self.bc.net().weights(), s, a, rng)?;
        // 3. actor: distillation towards the flow's ODE action plus the critic's pull
        let z = normal(rng, (b, ACT), DType::F32, &Device::Cpu)?;
        let target_action = sample_actions(&self.bc.net().detached(), s, &z, c.flow_steps)?;
        let mu = self.actor.forward_cat(&[s, &z])?;
        let distill = (&mu - &target_action)
            .and_then(|d| d.sqr())
            .and_then(|d| d.sum(1))
            .and_then(|d| d.mean_all())
            .ctx("distillation")?;
        let q_pi = self
            .critic
            .detached()
            .forward_cat(&[s, &clip_action(&mu)?])?
            .mean_all()
            .ctx("Q(s, μ)")?;
        let actor_loss = ((&distill * c.alpha)? - &q_pi).ctx("L_μ")?;
        // 4. one backward, one Adam step per network, Polyak
        let total = (&critic_loss + &bc_loss)
            .and_then(|t| t + &actor_loss)
            .ctx("L_Q + L_BC + L_μ")?;
        let mut grads = total.backward().ctx("FQL backward")?;
        if c.grad_clip > 0.0 {
            for store in [&self.critic_store, &self.bc_store, &self.actor_store] {
                clip_grad_norm(&mut grads, store, c.grad_clip)?;
            }
        }
        self.adam_critic.step(&grads)?;
        self.adam_bc.step(&grads)?;
        self.adam_actor.step(&grads)?;
        polyak_update(&self.target_store, &self.critic_store, c.tau)?;
        self.updates += 1;
        Ok(vec![
            ("train/critic_loss".into(), scalar(&critic_loss)?),
            ("train/bc_loss".into(), scalar(&bc_loss)?),
            ("train/actor_loss".into(), scalar(&actor_loss)?),
            ("fql/distill_loss".into(), scalar(&distill)?),
            ("train/q_mean".into(), q_mean),
        ])
    }

    fn act(
        &mut self,
        observations: &[f32],
        actions: &mut [f32],
        rng: &mut RunRng,
        explore: bool,
    ) -> Result<()> {
        let noise = Noise::for_acting(rng, explore);
        act_with_noise(observations, actions, (OBS, ACT), noise, |s, z| {
            self.act_tensor(s, z)
        })
    }

    fn act_from_noise(
        &mut self,
        observations: &[f32],
        noise: &[f32],
        actions: &mut [f32],
    ) -> Result<()> {
        act_with_noise(
            observations,
            actions,
            (OBS, ACT),
            Noise::Given(noise),
            |s, z| self.act_tensor(s, z),
        )
    }

    /// The one-step policy μ(s, z), clipped.
    fn exported_policy(&self) -> Result<ExportedPolicy> {
        let net = Network::from_weights(&self.actor.detached())?;
        Ok(ExportedPolicy::raw(PolicyGraph::NoiseConditioned { net }))
    }

    fn save(&self, dir: &Path) -> Result<()> {
        for (name, store, adam) in self.stores() {
            store.save(&dir.join(format!("fql.{name}.safetensors")), HashMap::new())?;
            adam.save(&dir.join(format!("fql.{name}.adam.safetensors")))?;
        }
        let meta = HashMap::from([("updates".to_string(), self.updates.to_string())]);
        self.target_store
            .save(&dir.join("fql.critic_target.safetensors"), meta)
    }

    fn load(&mut self, dir: &Path) -> Result<()> {
        self.critic_store
            .load(&dir.join("fql.critic.safetensors"))?;
        self.bc_store.load(&dir.join("fql.flow.safetensors"))?;
        self.actor_store.load(&dir.join("fql.actor.safetensors"))?;
        self.adam_critic
            .load(&dir.join("fql.critic.adam.safetensors"))?;
        self.adam_bc.load(&dir.join("fql.flow.adam.safetensors"))?;
        self.adam_actor
            .load(&dir.join("fql.actor.adam.safetensors"))?;
        let meta = self
            .target_store
            .load(&dir.join("fql.critic_target.safetensors"))?;
        self.updates = meta
            .get("updates")
            .and_then(|u| u.parse().ok())
            .ok_or_else(|| invalid("fql checkpoint has no update count"))?;
        Ok(())
    }
}

impl AlgoConfig for FqlConfig {
    type Algo = Fql;
    fn validate(&self) -> Result<()> {
        FqlConfig::validate(self)
    }
    fn build(self, rng: &mut RunRng) -> Result<Fql> {
        Fql::new(self, rng)
    }
    fn critics(&self) -> Option<usize> {
        Some(self.critics)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::seeded;

    fn small() -> FqlConfig {
        let mut c = FqlConfig::default();
        for (k, v) in [("hidden", "32x2"), ("critic_hidden", "32x2")] {
            c.set(k, v).unwrap();
        }
        c
    }

    fn batch(rng: &mut RunRng, b: usize) -> Batch {
        use crate::rng::uniform;
        let dev = Device::Cpu;
        Batch {
            observations: uniform(rng, -1.0, 1.0, (b, OBS), DType::F32, &dev).unwrap(),
            actions: uniform(rng, -1.0, 1.0, (b, ACT), DType::F32, &dev).unwrap(),
            rewards: uniform(rng, -1.0, 0.0, b, DType::F32, &dev).unwrap(),
            next_observations: uniform(rng, -1.0, 1.0, (b, OBS), DType::F32, &dev).unwrap(),
            terminals: Tensor::zeros(b, DType::F32, &dev).unwrap(),
            truncations: Tensor::zeros(b, DType::F32, &dev).unwrap(),
        }
    }

    #[test]
    fn the_actor_climbs_the_critic_and_save_load_continues_exactly() {
        let mut rng = seeded(3);
        let mut fql = Fql::new(small(), &mut rng).unwrap();
        let data = batch(&mut rng, 64);
        let mut first = None;
        let mut last = 0.0;
        for _ in 0..30 {
            let m = fql.update(&data, &mut rng).unwrap();
            let loss = m.iter().find(|(k, _)| k == "train/critic_loss").unwrap().1;
            first.get_or_insert(loss);
            last = loss;
            assert!(m.iter().all(|(_, v)| v.is_finite()));
        }
        assert!(
            last < first.unwrap(),
            "critic loss falls on a fixed batch: {first:?} → {last}"
        );
        // Round trip through a checkpoint, then both continue identically.
        let dir = std::env::temp_dir().join(format!("gyro-fql-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        fql.save(&dir).unwrap();
        let mut copy = Fql::new(small(), &mut seeded(99)).unwrap();
        copy.load(&dir).unwrap();
        let (mut r1, mut r2) = (seeded(5), seeded(5));
        let m1 = fql.update(&data, &mut r1).unwrap();
        let m2 = copy.update(&data, &mut r2).unwrap();
        assert_eq!(m1, m2);
        let obs = vec![0.1f32; 3 * OBS];
        let (mut a1, mut a2) = (vec![0.0; 3 * ACT], vec![0.0; 3 * ACT]);
        fql.act(&obs, &mut a1, &mut seeded(1), false).unwrap();
        copy.act(&obs, &mut a2, &mut seeded(1), false).unwrap();
        assert_eq!(a1, a2);
        assert!(a1.iter().all(|a| (-1.0..=1.0).contains(a)));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn with_alpha_large_the_actor_distills_the_flow() {
        // α ≫ |Q|: μ(s, z) must approach the BC flow's ODE action for the same z.
        let mut cfg = small();
        cfg.set("alpha", "1000").unwrap();
        cfg.set("lr", "0.003").unwrap();
        let mut rng = seeded(4);
        let mut fql = Fql::new(cfg, &mut rng).unwrap();
        let data = batch(&mut rng, 64);
        let gap = |fql: &Fql, rng: &mut RunRng| {
            let z = normal(rng, (64, ACT), DType::F32, &Device::Cpu).unwrap();
            let mu = fql
                .actor
                .detached()
                .forward_cat(&[&data.observations, &z])
                .unwrap();
            let ode = sample_actions(&fql.bc.net().detached(), &data.observations, &z, 10).unwrap();
            scalar(&(mu - ode).unwrap().sqr().unwrap().mean_all().unwrap()).unwrap()
        };
        let before = gap(&fql, &mut seeded(8));
        for _ in 0..150 {
            fql.update(&data, &mut rng).unwrap();
        }
        let after = gap(&fql, &mut seeded(8));
        assert!(after < 0.1 * before, "distillation gap {before} → {after}");
    }

    #[test]
    fn unknown_settings_are_errors() {
        let mut c = FqlConfig::default();
        assert!(c.set("alpah", "3").is_err());
        // `set` stores; validation is once, at build.
        c.set("alpha", "-1").unwrap();
        assert!(c.validate().is_err());
        assert!(c.set("critics", "many").is_err());
    }
}
