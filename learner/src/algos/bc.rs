//! BC: a flow policy trained by flow matching only (spec §1) — the baseline every flow algorithm
//! starts from, and the pretraining of QAM and TRQAM.

use std::collections::HashMap;
use std::path::Path;

use candle_core::DType;
use serde::{Deserialize, Serialize};

use super::registry::AlgoConfig;
use crate::algo::{act_with_noise, Algorithm, Metric, Noise};
use crate::error::{ensure, invalid, Context, Result};
use crate::export::ExportedPolicy;
use crate::flow::{bc_loss_sampled, FlowConfig, FlowPolicy};
use crate::optim::{clip_grad_norm, Adam, AdamConfig};
use crate::params::ParamStore;
use crate::replay::Batch;
use crate::rng::RunRng;

use super::kit::*;

/// BC hyperparameters (spec §0–§1 defaults; 256×3 GELU velocity field, K = 10).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BcConfig {
    pub flow: FlowConfig,
    pub lr: f64,
    /// Global-norm gradient clipping (0 disables it).
    pub grad_clip: f64,
}

impl Default for BcConfig {
    fn default() -> Self {
        BcConfig {
            flow: FlowConfig::default(),
            lr: 3e-4,
            grad_clip: 1.0,
        }
    }
}

impl BcConfig {
    /// Applies one `key=value` setting (`lr`, `grad_clip`, `hidden` as `256x3`, `flow_steps`).
    pub fn set(&mut self, key: &str, value: &str) -> Result<()> {
        let num = |v: &str| {
            v.parse::<f64>()
                .map_err(|_| invalid(format!("{key}: `{v}` is not a number")))
        };
        match key {
            "lr" => self.lr = num(value)?,
            "grad_clip" => self.grad_clip = num(value)?,
            "hidden" => self.flow.hidden = parse_hidden(value)?,
            "flow_steps" => {
                self.flow.steps = value
                    .parse()
                    .map_err(|_| invalid(format!("flow_steps: `{value}` is not a count")))?
            }
            other => {
                return Err(invalid(format!(
                    "unknown bc setting `{other}` (known: lr, grad_clip, hidden, flow_steps)"
                )))
            }
        }
        Ok(())
    }

    pub fn validate(&self) -> Result<()> {
        ensure!(
            self.lr.is_finite() && self.lr > 0.0,
            "lr must be > 0, got {}",
            self.lr
        );
        ensure!(
            self.grad_clip.is_finite() && self.grad_clip >= 0.0,
            "grad_clip must be ≥ 0"
        );
        self.flow.validate()
    }
}

pub struct Bc {
    config: BcConfig,
    store: ParamStore,
    policy: FlowPolicy,
    adam: Adam,
    updates: u64,
}

impl Bc {
    pub fn new(config: BcConfig, rng: &mut RunRng) -> Result<Bc> {
        config.validate()?;
        let mut store = ParamStore::cpu_f32();
        let policy = FlowPolicy::new(&mut store, "bc.v", &config.flow, rng)?;
        let adam = Adam::new(
            &store,
            AdamConfig {
                lr: config.lr,
                ..AdamConfig::default()
            },
        )?;
        Ok(Bc {
            config,
            store,
            policy,
            adam,
            updates: 0,
        })
    }

    pub fn policy(&self) -> &FlowPolicy {
        &self.policy
    }
}

impl Algorithm for Bc {
    fn name(&self) -> &'static str {
        "bc"
    }

    fn update(&mut self, batch: &Batch, rng: &mut RunRng) -> Result<Vec<Metric>> {
        let loss = bc_loss_sampled(
            &self.policy.net().weights(),
            &batch.observations,
            &batch.actions,
            rng,
        )?;
        let mut grads = loss.backward().ctx("L_BC backward")?;
        let norm = if self.config.grad_clip > 0.0 {
            clip_grad_norm(&mut grads, &self.store, self.config.grad_clip)?
        } else {
            crate::optim::grad_norm(&grads, &self.store)?
        };
        self.adam.step(&grads)?;
        self.updates += 1;
        let loss = loss
            .to_dtype(DType::F64)
            .and_then(|l| l.to_scalar::<f64>())
            .ctx("reading L_BC")?;
        Ok(vec![
            ("train/bc_loss".into(), loss),
            ("train/grad_norm".into(), norm),
        ])
    }

    fn act(
        &mut self,
        observations: &[f32],
        actions: &mut [f32],
        rng: &mut RunRng,
        explore: bool,
    ) -> Result<()> {
        let dims = (self.config.flow.obs_dim, self.config.flow.act_dim);
        let noise = Noise::for_acting(rng, explore);
        act_with_noise(observations, actions, dims, noise, |s, x0| {
            self.policy.act(s, x0)
        })
    }

    fn act_from_noise(
        &mut self,
        observations: &[f32],
        noise: &[f32],
        actions: &mut [f32],
    ) -> Result<()> {
        let dims = (self.config.flow.obs_dim, self.config.flow.act_dim);
        act_with_noise(observations, actions, dims, Noise::Given(noise), |s, x0| {
            self.policy.act(s, x0)
        })
    }

    fn exported_policy(&self) -> Result<ExportedPolicy> {
        Ok(ExportedPolicy::raw(self.policy.exported_graph()?))
    }

    fn save(&self, dir: &Path) -> Result<()> {
        let meta = HashMap::from([("updates".to_string(), self.updates.to_string())]);
        self.store.save(&dir.join("bc.safetensors"), meta)?;
        self.adam.save(&dir.join("bc.adam.safetensors"))
    }

    fn load(&mut self, dir: &Path) -> Result<()> {
        let meta = self.store.load(&dir.join("bc.safetensors"))?;
        self.adam.load(&dir.join("bc.adam.safetensors"))?;
        self.updates = meta
            .get("updates")
            .and_then(|u| u.parse().ok())
            .ok_or_else(|| invalid("bc checkpoint has no update count"))?;
        Ok(())
    }
}
impl AlgoConfig for BcConfig {
    type Algo = Bc;
    fn set(&mut self, key: &str, value: &str) -> Result<()> {
        BcConfig::set(self, key, value)
    }
    fn validate(&self) -> Result<()> {
        BcConfig::validate(self)
    }
    fn build(self, rng: &mut RunRng) -> Result<Bc> {
        Bc::new(self, rng)
    }
    /// The BC fit: one tracked forward and its parameter backward, 3B rows of v.
    fn update_gflop(&self, batch: usize) -> Option<f64> {
        let f = &self.flow;
        Some(3.0 * batch as f64 * row_flops(f.obs_dim + f.act_dim + 1, &f.hidden, f.act_dim) / 1e9)
    }
}
