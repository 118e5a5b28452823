//! ParPI — particle-based policy improvement (spec §5, which corrects the seed paper's squash
//! correction and JSD sign).
//!
//! Networks: the tanh-Gaussian policy π_φ, twin critics Q_1, Q_2 with Polyak targets and the
//! temperature α of [`super::sac`] (ReLU, 256×2), a discriminator f_ω(s, a) (ReLU MLP, optionally
//! spectrally normalized) and, offline, a tanh-Gaussian behaviour model π_β.
//!
//! One update (spec §5 steps 1–6):
//! 0. offline only: one maximum-likelihood step of π_β on the batch's (s, a);
//! 1. critic step, on the SAC target y = r + γ(1 − terminal)(min_j Q̄_j(s′, ã′) − α log π(ã′|s′))
//!    (`critic=sac`) or the SQL soft value by importance sampling
//!    V̄(s′) = α[logsumexp_i(min_j Q̄_j(s′, a_i)/α) − log M + d·log 2], a_i ~ U[−1, 1]^d
//!    (`critic=sql`, M = `sql_samples`);
//! 2. policy sample a_π = tanh(u_π) with its graph;
//! 3. Langevin particles in pre-tanh space from p(a|s) ∝ exp(Q(s, a)/α), Q = min(Q_1, Q_2):
//!    u⁽⁰⁾ = sg(u_π), u⁽ʲ⁺¹⁾ = u⁽ʲ⁾ + η ∇_u log p_u(u⁽ʲ⁾) + √(2η) ξ, j < K_L, with the corrected
//!    score ∇_u log p_u = (1/α)(1 − tanh² u) ⊙ ∇_a Q(s, tanh u) − 2 tanh u ([`langevin_score`]);
//!    Q is the online critic just stepped, its ∇_a by the hand-written VJP on detached weights;
//!    particles a′ = sg(tanh u⁽ᴷ⁾);
//! 4. one discriminator step on x_π = (s, sg a_π) against x′ = (s, a′) ([`Discrepancy`] lists
//!    the losses);
//! 5. policy step on L_π = α·mean log π(a_π|s) + L_adv, the gradient of L_adv reaching a_π
//!    through f_ω (whose weights are not stepped here), plus CAPS's temporal term with
//!    `smoothness` λ_T > 0 (as in SAC);
//! 6. temperature step (entropy target −d) and Polyak update of Q̄.
//!
//! # Offline (`offline=true`): the behaviour-regularized variant
//! The target becomes BRAC's policy-constrained p(a|s) ∝ π_β(a|s)·exp(Q(s, a)/α) with π_β a
//! tanh-Gaussian N(μ_β, σ_β²) in pre-tanh space, fitted to the batch's actions. In u-space this
//! target is p_u(u) ∝ N(u; μ_β, σ_β²)·exp(Q(s, tanh u)/α): π_β's own change of variables
//! ∇_u log π_β(tanh u) = −(u − μ_β)/σ_β² + 2 tanh u cancels the −2 tanh u of the online score,
//! so the score is (1/α)(1 − tanh² u) ⊙ ∇_a Q − (u − μ_β)/σ_β² (spec §5: "add ∇_u log π_β").
//! Chains start at the dataset actions (u⁽⁰⁾ = atanh a, |a| clipped to 1 − 10⁻³). The critic
//! is behaviour-regularized to the same target: the SAC soft value uses the KL penalty
//! −α(log π(ã′|s′) − log π_β(ã′|s′)) (BRAC-vp), and the SQL value draws a_i ~ π_β(·|s′), so
//! V̄(s′) = α[logsumexp_i(Q̄(s′, a_i)/α) − log M] = α log E_{π_β} exp(Q̄/α).
//! σ_β is bounded below by exp(`bc_log_std_min`) so that the prior's drift keeps the Langevin
//! step stable (η/σ_β² < 2).
//!
//! Acting: `explore` samples π; otherwise a = tanh μ.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Tensor};
use serde::{Deserialize, Serialize};

use super::registry::AlgoConfig;
use crate::algo::{Algorithm, Metric};
use crate::error::{ensure, invalid, Context, Result};
use crate::export::ExportedPolicy;
use crate::optim::{Adam, AdamConfig};
use crate::params::ParamStore;
use crate::replay::Batch;
use crate::rng::{normal, uniform, RunRng};

use super::kit::*;

const LN_2: f64 = std::f64::consts::LN_2;

/// |a| is clipped to this before atanh (dataset actions on the bounds).
pub const ATANH_CLIP: f64 = 1.0 - 1e-3;

// ---------------------------------------------------------------------------------------------
// Configuration
// ---------------------------------------------------------------------------------------------

/// Which critic ParPI trains (spec §5).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CriticKind {
    /// Twin Q with the SAC v2 target.
    #[default]
    Sac,
    /// Soft Q-learning: the soft value by importance sampling.
    Sql,
}

impl std::str::FromStr for CriticKind {
    type Err = crate::error::LearnerError;

    fn from_str(s: &str) -> Result<CriticKind> {
        match s.trim() {
            "sac" => Ok(CriticKind::Sac),
            "sql" => Ok(CriticKind::Sql),
            other => Err(invalid(format!("unknown critic `{other}` (sac, sql)"))),
        }
    }
}

/// The discrepancy between the policy and the particles (spec §5 step 4). f is high on the
/// policy's samples x_π and low on the particles x′.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Discrepancy {
    /// L_D = mean softplus(−f(x_π)) + mean softplus(f(x′)); policy term mean softplus(f(s, a_π)).
    /// Estimate: JSD ≈ log 2 − L_D/2.
    Jsd,
    /// Same L_D (f → log π/p′); policy term mean f(s, a_π). Estimate: KL(π‖p′) ≈ mean f(x_π).
    Rkl,
    /// L_D = mean f(x′) − mean f(x_π), spectrally normalized f; policy term mean f(s, a_π).
    /// Estimate: W1 ≈ mean f(x_π) − mean f(x′).
    #[default]
    WdSn,
    /// The same plus `gp_weight`·mean(‖∇_â f(s, â)‖ − c)², â = t a′ + (1 − t) sg(a_π), t ~ U(0, 1),
    /// c = `gp_center` (1, the spec's WGAN-GP penalty, by default; see [`ParpiConfig::gp_center`]).
    WdGp,
    /// L_D = mean relu(1 − f(x_π)) + mean relu(1 + f(x′)), spectrally normalized; policy term
    /// mean f(s, a_π).
    Hinge,
}

impl Discrepancy {
    /// Whether the discriminator is spectrally normalized.
    pub fn spectral_norm(self) -> bool {
        matches!(self, Discrepancy::WdSn | Discrepancy::Hinge)
    }
}

impl std::str::FromStr for Discrepancy {
    type Err = crate::error::LearnerError;

    fn from_str(s: &str) -> Result<Discrepancy> {
        match s.trim() {
            "jsd" => Ok(Discrepancy::Jsd),
            "rkl" => Ok(Discrepancy::Rkl),
            "wd-sn" => Ok(Discrepancy::WdSn),
            "wd-gp" => Ok(Discrepancy::WdGp),
            "hinge" => Ok(Discrepancy::Hinge),
            other => Err(invalid(format!(
                "unknown discrepancy `{other}` (jsd, rkl, wd-sn, wd-gp, hinge)"
            ))),
        }
    }
}

/// ParPI hyperparameters: SAC's (flattened: its keys are ParPI's keys) and ParPI's own, with the
/// spec §5 defaults (K_L = 5, η = 3e-4, M = 16, Adam 3e-4 for all, 256×2 ReLU).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ParpiConfig {
    #[serde(flatten)]
    pub sac: SacConfig,
    pub critic: CriticKind,
    pub discrepancy: Discrepancy,
    /// K_L.
    pub langevin_steps: usize,
    /// η.
    pub langevin_step: f64,
    /// M, the importance samples of the SQL soft value.
    pub sql_samples: usize,
    pub disc_hidden: Vec<usize>,
    pub disc_lr: f64,
    /// Weight of the gradient penalty (`wd-gp`).
    pub gp_weight: f64,
    /// The norm the gradient penalty pulls ‖∇_â f‖ to (`wd-gp`): 1 is the spec's (WGAN-GP), 0
    /// the zero-centered penalty of Mescheder et al. (2018), whose critic's slope shrinks with the
    /// difference of the two laws. Either needs a weight far below the spec's 10 in ParPI: π and
    /// the particles differ by a Langevin shift of O(η·K_L·∇Q/α), not a GAN's O(1), and at weight
    /// 10 the penalty's noise steers the critic and the policy drifts to bang-bang actions
    /// (`every_discrepancy_moves_the_policy_to_the_bandit_optimum`). On the gyroscope the
    /// one-centered penalty at 0.1 still went bang-bang in one of three seeds; zero-centered at
    /// 0.01 kept smooth voltages and learned fastest of the discrepancies (BENCHMARKS.md).
    pub gp_center: f64,
    /// The behaviour-regularized offline variant (see the module documentation).
    pub offline: bool,
    pub bc_hidden: Vec<usize>,
    pub bc_lr: f64,
    /// Lower bound of log σ_β (upper bound 2).
    pub bc_log_std_min: f64,
}

impl Default for ParpiConfig {
    fn default() -> Self {
        ParpiConfig {
            sac: SacConfig::default(),
            critic: CriticKind::Sac,
            discrepancy: Discrepancy::WdSn,
            langevin_steps: 5,
            langevin_step: 3e-4,
            sql_samples: 16,
            disc_hidden: vec![256, 256],
            disc_lr: 3e-4,
            gp_weight: 10.0,
            gp_center: 1.0,
            offline: false,
            bc_hidden: vec![256, 256],
            bc_lr: 3e-4,
            bc_log_std_min: -4.0,
        }
    }
}

const PARPI_KEYS: &str = "critic (sac | sql), discrepancy (jsd | rkl | wd-sn | wd-gp | hinge), \
langevin_steps, langevin_step (eta), sql_samples, disc_hidden, disc_lr, gp_weight, gp_center, offline, \
bc_hidden, bc_lr, bc_log_std_min; `hidden` and `lr` also set the discriminator's and π_β's";

impl ParpiConfig {
    /// Stores one `key=value` setting (ParPI's keys and SAC's); validation is at build.
    pub fn set(&mut self, key: &str, value: &str) -> Result<()> {
        match key {
            "critic" => self.critic = value.parse()?,
            "discrepancy" | "disc" => self.discrepancy = value.parse()?,
            "langevin_steps" => self.langevin_steps = parse_usize(key, value)?,
            "langevin_step" | "eta" => self.langevin_step = parse_f64(key, value)?,
            "sql_samples" => self.sql_samples = parse_usize(key, value)?,
            "disc_hidden" => self.disc_hidden = parse_hidden(value)?,
            "disc_lr" => self.disc_lr = parse_f64(key, value)?,
            "gp_weight" => self.gp_weight = parse_f64(key, value)?,
            "gp_center" => self.gp_center = parse_f64(key, value)?,
            "offline" => self.offline = parse_bool(key, value)?,
            "bc_hidden" => self.bc_hidden = parse_hidden(value)?,
            "bc_lr" => self.bc_lr = parse_f64(key, value)?,
            "bc_log_std_min" => self.bc_log_std_min = parse_f64(key, value)?,
            _ => {
                if !self.sac.set_field(key, value)? {
                    return Err(invalid(format!(
                        "unknown parpi setting `{key}` (known: {PARPI_KEYS}; {SAC_KEYS})"
                    )));
                }
                match key {
                    "hidden" => {
                        self.disc_hidden = self.sac.critic_hidden.clone();
                        self.bc_hidden = self.sac.critic_hidden.clone();
                    }
                    "lr" => {
                        self.disc_lr = self.sac.critic_lr;
                        self.bc_lr = self.sac.critic_lr;
                    }
                    _ => {}
                }
            }
        }
        Ok(())
    }

    /// The gradient penalty of `wd-gp`.
    pub fn penalty(&self) -> Penalty {
        Penalty {
            weight: self.gp_weight,
            center: self.gp_center,
        }
    }

    pub fn validate(&self) -> Result<()> {
        self.sac.validate()?;
        ensure!(self.langevin_steps >= 1, "langevin_steps must be ≥ 1");
        ensure!(
            self.langevin_step.is_finite() && self.langevin_step > 0.0,
            "langevin_step must be > 0, got {}",
            self.langevin_step
        );
        ensure!(self.sql_samples >= 1, "sql_samples must be ≥ 1");
        ensure!(
            !self.disc_hidden.is_empty() && !self.bc_hidden.is_empty(),
            "the discriminator and π_β need at least one hidden layer"
        );
        for (name, lr) in [("disc_lr", self.disc_lr), ("bc_lr", self.bc_lr)] {
            ensure!(lr.is_finite() && lr > 0.0, "{name} must be > 0, got {lr}");
        }
        ensure!(
            self.gp_weight.is_finite() && self.gp_weight >= 0.0,
            "gp_weight must be ≥ 0, got {}",
            self.gp_weight
        );
        ensure!(
            self.gp_center.is_finite() && self.gp_center >= 0.0,
            "gp_center must be ≥ 0 (1: WGAN-GP, 0: zero-centered), got {}",
            self.gp_center
        );
        ensure!(
            self.bc_log_std_min.is_finite() && self.bc_log_std_min < 2.0,
            "bc_log_std_min must be < 2, got {}",
            self.bc_log_std_min
        );
        if self.offline {
            let ratio = self.langevin_step * (-2.0 * self.bc_log_std_min).exp();
            ensure!(
                ratio.is_finite() && ratio < 2.0,
                "offline Langevin is unstable: η/σ_β,min² = {ratio:.3} ≥ 2 (raise bc_log_std_min or lower langevin_step)"
            );
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// Langevin particles in pre-tanh space (step 3)
// ---------------------------------------------------------------------------------------------

/// The behaviour prior of the offline target in pre-tanh space: N(μ_β, σ_β²), each `[B, d]`.
pub struct BehaviourPrior {
    pub mu: Tensor,
    pub log_std: Tensor,
}

/// ∇_u log p_u(u) of the Langevin target (`[B, d]`), given ∇_a Q at a = tanh u:
/// online (1/α)(1 − tanh² u) ⊙ ∇_a Q − 2 tanh u; with a behaviour prior
/// (1/α)(1 − tanh² u) ⊙ ∇_a Q − (u − μ_β)/σ_β² (see the module documentation).
pub fn langevin_score(
    u: &Tensor,
    grad_q: &Tensor,
    alpha: f64,
    prior: Option<&BehaviourPrior>,
) -> Result<Tensor> {
    let a = u.tanh().ctx("tanh u")?;
    let jac = a
        .sqr()
        .and_then(|t| t.affine(-1.0, 1.0))
        .ctx("1 − tanh² u")?;
    let drift = jac
        .mul(grad_q)
        .and_then(|t| t.affine(1.0 / alpha, 0.0))
        .ctx("(1/α)(1 − tanh² u) ∇_a Q")?;
    match prior {
        None => (drift - (a * 2.0)?).ctx("Langevin score"),
        Some(p) => {
            let inv_var = p
                .log_std
                .affine(-2.0, 0.0)
                .and_then(|t| t.exp())
                .ctx("1/σ_β²")?;
            let pull = (u - &p.mu)
                .and_then(|d| d.mul(&inv_var))
                .ctx("(u − μ_β)/σ_β²")?;
            (drift - pull).ctx("Langevin score with the behaviour prior")
        }
    }
}

/// `steps` unadjusted Langevin steps u ← u + η ∇_u log p_u(u) + √(2η) ξ from `u0` (`[B, d]`);
/// `grad_q(a)` returns ∇_a Q at the actions a = tanh u. Returns u⁽ᴷ⁾ (no graph).
pub fn langevin(
    u0: &Tensor,
    steps: usize,
    eta: f64,
    alpha: f64,
    prior: Option<&BehaviourPrior>,
    grad_q: &mut dyn FnMut(&Tensor) -> Result<Tensor>,
    rng: &mut RunRng,
) -> Result<Tensor> {
    let mut u = u0.detach();
    let noise_scale = (2.0 * eta).sqrt();
    for _ in 0..steps {
        let a = u.tanh().ctx("tanh u")?;
        let score = langevin_score(&u, &grad_q(&a)?, alpha, prior)?;
        let xi = normal(rng, u.shape(), u.dtype(), u.device())?;
        u = ((score * eta)? + (xi * noise_scale)?)
            .and_then(|step| step + &u)
            .ctx("Langevin step")?;
    }
    Ok(u)
}

/// atanh of |a| clipped to [`ATANH_CLIP`]: ½ log((1 + a)/(1 − a)).
pub fn atanh_clipped(a: &Tensor) -> Result<Tensor> {
    let a = a.clamp(-ATANH_CLIP, ATANH_CLIP).ctx("clipping actions")?;
    let num = a.affine(1.0, 1.0).ctx("1 + a")?;
    let den = a.affine(-1.0, 1.0).ctx("1 − a")?;
    num.div(&den)
        .and_then(|r| r.log())
        .and_then(|r| r.affine(0.5, 0.0))
        .ctx("atanh a")
}

mod discriminator;
pub use discriminator::*;

impl AlgoConfig for ParpiConfig {
    type Algo = Parpi;
    fn set(&mut self, key: &str, value: &str) -> Result<()> {
        ParpiConfig::set(self, key, value)
    }
    fn validate(&self) -> Result<()> {
        ParpiConfig::validate(self)
    }
    fn build(self, rng: &mut RunRng) -> Result<Parpi> {
        Parpi::new(self, rng)
    }
    /// The discrepancy, the penalty's centre and weight where they differ from the spec's, η when
    /// not the default, `-sql` for the SQL critic, `-brac` offline: `-wd-gp0@0.01-sql`.
    fn variant(&self) -> String {
        let default = ParpiConfig::default();
        let name = |v: serde_json::Result<serde_json::Value>| match v {
            Ok(serde_json::Value::String(s)) => s,
            _ => String::new(),
        };
        let discrepancy = name(serde_json::to_value(self.discrepancy));
        let mut label = format!("-{discrepancy}");
        if discrepancy == "wd-gp" {
            if self.gp_center != default.gp_center {
                label.push_str(&format!("{}", self.gp_center));
            }
            if self.gp_weight != default.gp_weight {
                label.push_str(&format!("@{}", self.gp_weight));
            }
        }
        if self.langevin_step != default.langevin_step {
            label.push_str(&format!(" η={}", self.langevin_step));
        }
        if name(serde_json::to_value(self.critic)) == "sql" {
            label.push_str("-sql");
        }
        if self.offline {
            label.push_str("-brac");
        }
        label.push_str(&self.sac.policy_variant());
        label
    }
    fn critics(&self) -> Option<usize> {
        Some(2)
    }
}

// ---------------------------------------------------------------------------------------------
// The agent
// ---------------------------------------------------------------------------------------------

/// π_β, the offline behaviour model, with its optimizer.
struct Behaviour {
    store: ParamStore,
    model: TanhGaussian,
    adam: Adam,
}

/// The ParPI agent.
pub struct Parpi {
    config: ParpiConfig,
    config_record: ConfigRecord,
    core: SoftCore,
    disc: Discriminator,
    bc: Option<Behaviour>,
    updates: u64,
}

impl Parpi {
    pub fn new(config: ParpiConfig, rng: &mut RunRng) -> Result<Parpi> {
        config.validate()?;
        let config_record = ConfigRecord::of(&config, "ParPI")?;
        let core = SoftCore::new(config.sac.clone(), "parpi", rng)?;
        let (o, d) = (config.sac.obs_dim, config.sac.act_dim);
        let disc = Discriminator::new(
            "parpi.disc",
            o,
            d,
            &config.disc_hidden,
            config.discrepancy.spectral_norm(),
            config.disc_lr,
            DType::F32,
            rng,
        )?;
        let bc = if config.offline {
            let mut store = ParamStore::cpu_f32();
            let model = TanhGaussian::new(
                &mut store,
                "parpi.bc",
                o,
                &config.bc_hidden,
                d,
                (config.bc_log_std_min, 2.0),
                rng,
            )?;
            let adam = Adam::new(&store, AdamConfig::default().with_lr(config.bc_lr))?;
            Some(Behaviour { store, model, adam })
        } else {
            None
        };
        Ok(Parpi {
            config,
            config_record,
            core,
            disc,
            bc,
            updates: 0,
        })
    }

    pub fn config(&self) -> &ParpiConfig {
        &self.config
    }

    pub fn core(&self) -> &SoftCore {
        &self.core
    }

    pub fn discriminator(&self) -> &Discriminator {
        &self.disc
    }

    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// π_β's (μ_β, log σ_β) at `s`, detached (offline only).
    fn prior(&self, s: &Tensor) -> Result<Option<BehaviourPrior>> {
        match &self.bc {
            Some(bc) => {
                let (mu, log_std) = bc.model.dist(&bc.model.mlp().detached(), s)?;
                Ok(Some(BehaviourPrior { mu, log_std }))
            }
            None => Ok(None),
        }
    }

    /// Step 0 (offline): one step of −mean log N(atanh a; μ_β(s), σ_β(s)) (the Jacobian of tanh
    /// does not depend on β).
    fn bc_step(&mut self, s: &Tensor, a: &Tensor) -> Result<Option<f64>> {
        let Some(bc) = &mut self.bc else {
            return Ok(None);
        };
        let (mu, log_std) = bc.model.dist(&bc.model.mlp().weights(), s)?;
        let loss = gaussian_log_prob(&atanh_clipped(a)?, &mu, &log_std)?
            .mean_all()
            .and_then(|l| l.neg())
            .ctx("L_β")?;
        let value = scalar(&loss)?;
        adam_step(
            &loss,
            &bc.store,
            &mut bc.adam,
            self.config.sac.grad_clip,
            "L_β",
        )?;
        Ok(Some(value))
    }

    /// The SQL soft value V̄(s′) = α[logsumexp_i(min_j Q̄_j(s′, a_i)/α) − log M + d·log 2],
    /// a_i ~ U[−1, 1]^d; offline a_i ~ π_β(·|s′) and no d·log 2.
    fn sql_value(&self, s2: &Tensor, alpha: f64, rng: &mut RunRng) -> Result<Tensor> {
        let (b, o) = s2.dims2().ctx("s′")?;
        let (m, d) = (self.config.sql_samples, self.config.sac.act_dim);
        let s_rep = s2
            .unsqueeze(1)
            .and_then(|s| s.broadcast_as((b, m, o)))
            .and_then(|s| s.contiguous())
            .and_then(|s| s.reshape((b * m, o)))
            .ctx("repeating s′")?;
        let (a, log_volume) = match self.prior(&s_rep)? {
            None => (
                uniform(rng, -1.0, 1.0, (b * m, d), s2.dtype(), s2.device())?,
                d as f64 * LN_2,
            ),
            Some(p) => {
                let xi = normal(rng, (b * m, d), s2.dtype(), s2.device())?;
                let u = (p.log_std.exp()? * xi)
                    .and_then(|n| n + &p.mu)
                    .ctx("u ~ π_β")?;
                (u.tanh().ctx("a ~ π_β")?, 0.0)
            }
        };
        let q = self
            .core
            .critic()
            .target_q(&s_rep, &a)?
            .min(0)
            .and_then(|q| q.reshape((b, m)))
            .ctx("min_j Q̄_j(s′, a_i)")?;
        (q / alpha)
            .and_then(|q| q.log_sum_exp(1))
            .and_then(|l| l.affine(alpha, alpha * (log_volume - (m as f64).ln())))
            .ctx("SQL soft value")
    }
}

impl Algorithm for Parpi {
    fn name(&self) -> &'static str {
        "parpi"
    }

    fn update(&mut self, batch: &Batch, rng: &mut RunRng) -> Result<Vec<Metric>> {
        let c = self.config.clone();
        let bt = self.core.tensors(batch)?;
        let alpha = self.core.alpha()?;
        let mut metrics: Vec<Metric> = Vec::new();
        // 0. offline: π_β by maximum likelihood on the batch
        if let Some(l) = self.bc_step(&bt.s, &bt.a)? {
            metrics.push(("parpi/bc_loss".into(), l));
        }
        // 1. critic step
        let next = match c.critic {
            CriticKind::Sac => match &self.bc {
                None => self.core.soft_value(&bt.s2, alpha, rng, None)?,
                Some(bc) => {
                    let w = bc.model.mlp().detached();
                    let log_prior = |s: &Tensor, u: &Tensor| -> Result<Tensor> {
                        let (mu, log_std) = bc.model.dist(&w, s)?;
                        tanh_gaussian_log_prob(u, &mu, &log_std)
                    };
                    self.core.soft_value(&bt.s2, alpha, rng, Some(&log_prior))?
                }
            },
            CriticKind::Sql => self.sql_value(&bt.s2, alpha, rng)?,
        };
        let y = td_target(&bt, c.sac.discount, &next)?;
        let (critic_loss, q_mean, skip_q) = self.core.critic_step(&bt, &y)?;
        // 2. policy sample a_π = tanh(u_π), keeping its graph
        let pi = self.core.sample_tracked(&bt.s, rng)?;
        let a_pi = pi.a.detach();
        // 3. Langevin particles in pre-tanh space, Q = min(Q_1, Q_2)
        let prior = self.prior(&bt.s)?;
        let u0 = match prior {
            None => pi.u.detach(),
            Some(_) => atanh_clipped(&bt.a)?,
        };
        let critic = self.core.critic();
        let u_k = langevin(
            &u0,
            c.langevin_steps,
            c.langevin_step,
            alpha,
            prior.as_ref(),
            &mut |a: &Tensor| Ok(critic.min_q_and_grad(&bt.s, a)?.1),
            rng,
        )?;
        let a_p = u_k.tanh().ctx("a′ = tanh u⁽ᴷ⁾")?.detach();
        let b = bt.s.dim(0).ctx("rows")?;
        let q_both = critic.min_q(
            &Tensor::cat(&[&bt.s, &bt.s], 0).ctx("[s; s]")?,
            &Tensor::cat(&[&a_p, &a_pi], 0).ctx("[a′; a_π]")?,
        )?;
        let q_gain = scalar(
            &(q_both.narrow(0, 0, b)? - q_both.narrow(0, b, b)?)
                .and_then(|g| g.mean_all())
                .ctx("Q(a′) − Q(a_π)")?,
        )?;
        // How far the chains carry the policy's samples, and how many end on the bounds: an
        // unstable step (η·∇Q/α large against Q's curvature) shows as particles at |a| ≈ 1.
        let particle_shift = scalar(&(&a_p - &a_pi)?.abs()?.mean_all().ctx("mean |a′ − a_π|")?)?;
        let particle_saturation = scalar(
            &a_p.abs()?
                .ge(0.99)?
                .to_dtype(a_p.dtype())?
                .mean_all()
                .ctx("share of |a′| ≥ 0.99")?,
        )?;
        // 4. discriminator on x_π = (s, sg a_π) against x′ = (s, a′)
        let x_pi = Tensor::cat(&[&bt.s, &a_pi], 1).ctx("x_π")?;
        let x_p = Tensor::cat(&[&bt.s, &a_p], 1).ctx("x′")?;
        let x_hat = match c.discrepancy {
            Discrepancy::WdGp => {
                let t = uniform(rng, 0.0, 1.0, (b, 1), a_p.dtype(), a_p.device())?;
                let a_hat = (a_p.broadcast_mul(&t)? + a_pi.broadcast_mul(&t.affine(-1.0, 1.0)?)?)
                    .ctx("â = t a′ + (1 − t) a_π")?;
                Some(Tensor::cat(&[&bt.s, &a_hat], 1).ctx("x̂")?)
            }
            _ => None,
        };
        let d = self
            .disc
            .step(c.discrepancy, &x_pi, &x_p, x_hat.as_ref(), c.penalty())?;
        // 5. policy: L_π = α·mean log π(a_π|s) + L_adv (gradient through f_ω into a_π)
        let adv = self.disc.policy_term(
            c.discrepancy,
            &Tensor::cat(&[&bt.s, &pi.a], 1).ctx("(s, a_π)")?,
        )?;
        let log_pi = pi.log_prob.mean_all().ctx("mean log π")?;
        let mean_log_prob = scalar(&log_pi)?;
        let adv_value = scalar(&adv)?;
        let mut actor_loss = ((log_pi * alpha)? + adv).ctx("L_π")?;
        let smoothness = self.core.temporal_smoothness(&bt.s, &bt.s2)?;
        if let Some((term, _)) = &smoothness {
            actor_loss = (actor_loss + term).ctx("L_π + λ_T · D")?;
        }
        let actor_value = scalar(&actor_loss)?;
        let skip_pi = self.core.policy_step(&actor_loss)?;
        // 6. temperature, Polyak
        self.core.temperature_step(mean_log_prob)?;
        self.core.polyak()?;
        self.updates += 1;
        metrics.extend([
            ("train/critic_loss".into(), critic_loss),
            ("train/actor_loss".into(), actor_value),
            ("train/q_mean".into(), q_mean),
            ("train/entropy".into(), -mean_log_prob),
            ("alpha".into(), alpha),
            ("parpi/disc_loss".into(), d.loss),
            ("parpi/divergence".into(), d.estimate),
            ("parpi/grad_penalty".into(), d.penalty),
            ("parpi/adv_loss".into(), adv_value),
            ("parpi/particle_q_gain".into(), q_gain),
            ("parpi/particle_shift".into(), particle_shift),
            ("parpi/particle_saturation".into(), particle_saturation),
            (
                "train/nonfinite_grads".into(),
                (skip_q as u8 + skip_pi as u8) as f64,
            ),
        ]);
        if let Some((_, distance)) = smoothness {
            metrics.push(("train/action_change".into(), distance));
        }
        Ok(metrics)
    }

    fn act(
        &mut self,
        observations: &[f32],
        actions: &mut [f32],
        rng: &mut RunRng,
        explore: bool,
    ) -> Result<()> {
        self.core.act(observations, actions, rng, explore)
    }

    fn exported_policy(&self) -> Result<ExportedPolicy> {
        self.core.exported_policy()
    }

    fn save(&self, dir: &Path) -> Result<()> {
        self.core.save(dir, "parpi")?;
        self.disc.save(dir, "parpi.disc")?;
        if let Some(bc) = &self.bc {
            bc.store
                .save(&dir.join("parpi.bc.safetensors"), HashMap::new())?;
            bc.adam.save(&dir.join("parpi.bc.adam.safetensors"))?;
        }
        write_state(
            dir,
            "parpi",
            &self.config_record,
            &[("updates", self.updates)],
        )
    }

    fn load(&mut self, dir: &Path) -> Result<()> {
        let counters = read_state(dir, "parpi", &self.config_record, &["updates"])?;
        self.core.load(dir, "parpi")?;
        self.disc.load(dir, "parpi.disc")?;
        if let Some(bc) = &mut self.bc {
            bc.store.load(&dir.join("parpi.bc.safetensors"))?;
            bc.adam.load(&dir.join("parpi.bc.adam.safetensors"))?;
        }
        self.updates = counters[0];
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// Tests (spec §7)
// ---------------------------------------------------------------------------------------------

#[cfg(test)]
mod tests {
    use super::super::kit::testkit::{bandit_batch, check_resume, vec_f64};
    use super::super::kit::{log_one_minus_tanh_sq, TwinCritic};
    use super::*;
    use crate::rng::seeded;
    use candle_core::Device;
    use gyro_sim::{ACT_DIM, OBS_DIM};

    const DEV: Device = Device::Cpu;

    fn t64(v: Vec<f64>, shape: (usize, usize)) -> Tensor {
        Tensor::from_vec(v, shape, &DEV).unwrap()
    }

    /// Central differences of a scalar function of a vector.
    fn fd_grad(x: &[f64], eps: f64, f: &mut dyn FnMut(&[f64]) -> f64) -> Vec<f64> {
        (0..x.len())
            .map(|i| {
                let mut p = x.to_vec();
                p[i] += eps;
                let fp = f(&p);
                p[i] -= 2.0 * eps;
                (fp - f(&p)) / (2.0 * eps)
            })
            .collect()
    }

    fn assert_close(got: &[f64], want: &[f64], tol: f64, what: &str) {
        assert_eq!(got.len(), want.len(), "{what}: lengths");
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!(
                (g - w).abs() <= tol * (1.0 + w.abs()),
                "{what}[{i}]: {g} vs {w}"
            );
        }
    }

    /// The Langevin score, squash term included (and the offline prior), against central
    /// differences of log p_u(u) = min_j Q_j(s, tanh u)/α + Σ log(1 − tanh² u) (online) or
    /// min_j Q_j(s, tanh u)/α + Σ log N(u; μ_β, σ_β) (offline), in f64.
    #[test]
    fn langevin_score_matches_finite_differences() {
        let mut rng = seeded(21);
        let (b, o, d) = (5, 3, 2);
        let critic = TwinCritic::new("q", o, d, &[16, 16], false, DType::F64, &mut rng).unwrap();
        let s = normal(&mut rng, (b, o), DType::F64, &DEV).unwrap();
        let u = (normal(&mut rng, (b, d), DType::F64, &DEV).unwrap() * 1.5).unwrap();
        let prior = BehaviourPrior {
            mu: normal(&mut rng, (b, d), DType::F64, &DEV).unwrap(),
            log_std: uniform(&mut rng, -1.0, 0.5, (b, d), DType::F64, &DEV).unwrap(),
        };
        let alpha = 0.3;
        for offline in [false, true] {
            let p = offline.then_some(&prior);
            let a = u.tanh().unwrap();
            let (_, gq) = critic.min_q_and_grad(&s, &a).unwrap();
            let score = vec_f64(&langevin_score(&u, &gq, alpha, p).unwrap());
            let mut log_p = |x: &[f64]| -> f64 {
                let ut = t64(x.to_vec(), (b, d));
                let q = vec_f64(&critic.min_q(&s, &ut.tanh().unwrap()).unwrap());
                let extra = match p {
                    None => vec_f64(&log_one_minus_tanh_sq(&ut).unwrap()),
                    Some(p) => vec_f64(&gaussian_log_prob(&ut, &p.mu, &p.log_std).unwrap()),
                };
                q.iter().sum::<f64>() / alpha + extra.iter().sum::<f64>()
            };
            let fd = fd_grad(&vec_f64(&u), 1e-6, &mut log_p);
            assert_close(&score, &fd, 1e-6, &format!("score (offline {offline})"));
        }
    }

    /// Truncated-normal moments on (−1, 1) by the midpoint rule: N(m, v) restricted, or any
    /// density in u given by `log_p_u` mapped through tanh.
    fn moments_u(log_p_u: &dyn Fn(f64) -> f64) -> (f64, f64) {
        let (lo, hi, n) = (-12.0, 12.0, 400_000);
        let h = (hi - lo) / n as f64;
        let (mut z, mut m1, mut m2) = (0.0, 0.0, 0.0);
        for i in 0..n {
            let u = lo + (i as f64 + 0.5) * h;
            let w = log_p_u(u).exp();
            let a = u.tanh();
            z += w;
            m1 += w * a;
            m2 += w * a * a;
        }
        let mean = m1 / z;
        (mean, m2 / z - mean * mean)
    }

    /// Spec §7: with a quadratic Q(a) = −½ Σ p_i (a_i − m_i)² the chains' stationary law is
    /// known. Online it is exp(Q/α) on (−1, 1)^d in action space (a truncated Gaussian, u-density
    /// exp(Q(tanh u)/α)(1 − tanh² u)); offline N(u; μ_β, σ_β²)·exp(Q(tanh u)/α) in u.
    #[test]
    fn langevin_reaches_the_stationary_law_of_a_quadratic_q() {
        let (m, p, alpha) = ([0.3, -0.8], [10.0, 16.0], 0.9);
        let (mu_b, sd_b) = ([0.5, -0.5], [0.6, 0.4]);
        let n = 4000;
        for offline in [false, true] {
            let mut rng = seeded(if offline { 8 } else { 7 });
            let prior = BehaviourPrior {
                mu: t64((0..n).flat_map(|_| mu_b).collect(), (n, 2)),
                log_std: t64((0..n).flat_map(|_| sd_b.map(f64::ln)).collect(), (n, 2)),
            };
            let mv = t64((0..n).flat_map(|_| m).collect(), (n, 2));
            let pv = t64((0..n).flat_map(|_| p).collect(), (n, 2));
            // ∇_a Q = −p (a − m)
            let mut grad_q = |a: &Tensor| -> Result<Tensor> { Ok((a - &mv)?.mul(&pv)?.neg()?) };
            let u0 = normal(&mut rng, (n, 2), DType::F64, &DEV).unwrap();
            let u = langevin(
                &u0,
                3000,
                2e-3,
                alpha,
                offline.then_some(&prior),
                &mut grad_q,
                &mut rng,
            )
            .unwrap();
            let a = vec_f64(&u.tanh().unwrap());
            for j in 0..2 {
                let q = |u: f64| -0.5 * p[j] * (u.tanh() - m[j]).powi(2) / alpha;
                let (want_mean, want_var) = if offline {
                    moments_u(&|u| q(u) - 0.5 * ((u - mu_b[j]) / sd_b[j]).powi(2))
                } else {
                    moments_u(&|u| q(u) + (1.0 - u.tanh().powi(2)).ln())
                };
                let xs: Vec<f64> = (0..n).map(|i| a[2 * i + j]).collect();
                let mean = xs.iter().sum::<f64>() / n as f64;
                let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
                eprintln!(
                    "Langevin (offline {offline}) dim {j}: mean {mean:.4} (law {want_mean:.4}), var {var:.4} (law {want_var:.4})"
                );
                let se = (want_var / n as f64).sqrt();
                assert!(
                    (mean - want_mean).abs() < 4.0 * se,
                    "mean {mean} vs {want_mean}"
                );
                assert!(
                    (var / want_var - 1.0).abs() < 0.08,
                    "var {var} vs {want_var}"
                );
            }
        }
    }

    #[test]
    fn atanh_is_the_inverse_of_tanh() {
        let a = Tensor::new(&[[-0.9f64, 0.0, 0.5, 1.0, -1.0]], &DEV).unwrap();
        let u = vec_f64(&atanh_clipped(&a).unwrap());
        for (x, y) in [-0.9f64, 0.0, 0.5, ATANH_CLIP, -ATANH_CLIP].iter().zip(u) {
            assert!((x.atanh() - y).abs() < 1e-12);
        }
    }

    fn small_disc(sn: bool, seed: u64) -> Discriminator {
        Discriminator::new("f", 2, 2, &[7, 5], sn, 1e-3, DType::F64, &mut seeded(seed)).unwrap()
    }

    /// Sets every parameter of `store` from the flat vector `x` (in store order).
    fn set_flat(store: &ParamStore, x: &[f64]) {
        let mut k = 0;
        for (_, v) in store.iter() {
            let n = v.elem_count();
            v.set(&Tensor::from_vec(x[k..k + n].to_vec(), v.dims(), &DEV).unwrap())
                .unwrap();
            k += n;
        }
    }

    fn flat(store: &ParamStore) -> Vec<f64> {
        store
            .iter()
            .flat_map(|(_, v)| vec_f64(v.as_tensor()))
            .collect()
    }

    fn flat_grads(store: &ParamStore, loss: &Tensor) -> Vec<f64> {
        let g = loss.backward().unwrap();
        store
            .iter()
            .flat_map(|(_, v)| match g.get(v.as_tensor()) {
                Some(t) => vec_f64(t),
                None => vec![0.0; v.elem_count()],
            })
            .collect()
    }

    /// The spectrally normalized discriminator's parameter gradient (through W/σ(W) with the
    /// power-iteration vectors held fixed) against central differences, and σ against the exact
    /// largest singular value after enough power iterations.
    #[test]
    fn spectral_norm_gradient_matches_finite_differences() {
        let d = small_disc(true, 31);
        let mut rng = seeded(32);
        let x = normal(&mut rng, (6, 4), DType::F64, &DEV).unwrap();
        let c = normal(&mut rng, 6, DType::F64, &DEV).unwrap();
        d.power_iteration().unwrap();
        let obj = |d: &Discriminator, tracked: bool| {
            disc_forward(&d.layers(tracked).unwrap(), &x)
                .unwrap()
                .0
                .mul(&c)
                .unwrap()
                .sum_all()
                .unwrap()
        };
        let g = flat_grads(d.store(), &obj(&d, true));
        let base = flat(d.store());
        let fd = fd_grad(&base, 1e-6, &mut |p| {
            set_flat(d.store(), p);
            scalar(&obj(&d, false)).unwrap()
        });
        set_flat(d.store(), &base);
        assert_close(&g, &fd, 1e-6, "∂ ⟨c, f_SN(x)⟩ / ∂ω");
        // Every normalized layer has spectral norm 1: σ → the top singular value of W.
        for _ in 0..200 {
            d.power_iteration().unwrap();
        }
        for (i, l) in d.mlp.detached().layers().iter().enumerate() {
            // Top eigenvalue of WᵀW by many plain power iterations in f64.
            let w = &l.w;
            let wtw = w.t().unwrap().matmul(w).unwrap();
            let mut v = Tensor::ones((wtw.dim(0).unwrap(), 1), DType::F64, &DEV).unwrap();
            for _ in 0..2000 {
                v = normalize(&wtw.matmul(&v).unwrap()).unwrap();
            }
            let lambda = scalar(&v.t().unwrap().matmul(&wtw).unwrap().matmul(&v).unwrap()).unwrap();
            let sigma = d.sigma(i).unwrap();
            assert!(
                (sigma - lambda.sqrt()).abs() < 1e-8,
                "layer {i}: σ {sigma} vs {}",
                lambda.sqrt()
            );
            let (u, vv) = d.sn_vectors(i).unwrap();
            let wn = sn_weight(w, &u, &vv).unwrap();
            let wtw = wn.t().unwrap().matmul(&wn).unwrap();
            let mut v = Tensor::ones((wtw.dim(0).unwrap(), 1), DType::F64, &DEV).unwrap();
            for _ in 0..2000 {
                v = normalize(&wtw.matmul(&v).unwrap()).unwrap();
            }
            let top = scalar(&v.t().unwrap().matmul(&wtw).unwrap().matmul(&v).unwrap()).unwrap();
            assert!((top.sqrt() - 1.0).abs() < 1e-8, "‖W/σ‖₂ = {}", top.sqrt());
        }
    }

    /// The gradient penalty's parameter gradient (the "double backward") against central
    /// differences of a penalty whose input gradient is itself taken by central differences of
    /// f, in f64, with and without spectral normalization.
    #[test]
    fn gradient_penalty_double_backward_matches_finite_differences() {
        for sn in [false, true] {
            let d = small_disc(sn, 41);
            let mut rng = seeded(42);
            let x = normal(&mut rng, (6, 4), DType::F64, &DEV).unwrap();
            // The analytic input gradient agrees with differences of f.
            let layers = d.layers(false).unwrap();
            let (_, masks) = disc_forward(&layers, &x).unwrap();
            let g = vec_f64(&disc_input_grad(&layers, &masks).unwrap());
            let fx = |p: &[f64], layers: &[DiscLayer]| -> f64 {
                vec_f64(&disc_forward(layers, &t64(p.to_vec(), (6, 4))).unwrap().0)
                    .iter()
                    .sum()
            };
            let fd = fd_grad(&vec_f64(&x), 1e-6, &mut |p| fx(p, &layers));
            assert_close(&g, &fd, 1e-7, "∇_x f");
            // The penalty's weight gradient, one- and zero-centered.
            for center in [1.0, 0.0] {
                let penalty = gradient_penalty(&d.layers(true).unwrap(), &x, 2, 2, center).unwrap();
                let gw = flat_grads(d.store(), &penalty);
                assert!(
                    gw.iter().any(|v| v.abs() > 1e-3),
                    "the penalty moves the weights"
                );
                let base = flat(d.store());
                let xs = vec_f64(&x);
                let fd = fd_grad(&base, 1e-5, &mut |p| {
                    set_flat(d.store(), p);
                    let layers = d.layers(false).unwrap();
                    // ∇_a f by differences of f, row by row (f sums rows, rows are independent).
                    let gx = fd_grad(&xs, 1e-5, &mut |q| fx(q, &layers));
                    (0..6)
                        .map(|r| {
                            ((gx[4 * r + 2].powi(2) + gx[4 * r + 3].powi(2) + SN_EPS).sqrt()
                                - center)
                                .powi(2)
                        })
                        .sum::<f64>()
                        / 6.0
                });
                set_flat(d.store(), &base);
                let what = format!("∂ penalty / ∂ω (sn {sn}, center {center})");
                assert_close(&gw, &fd, 1e-5, &what);
            }
        }
    }

    /// Samples of (s = 0, a) with a ~ N(mean, 1), as discriminator inputs (obs_dim 1, act_dim 1).
    fn gauss_inputs(n: usize, mean: f64, rng: &mut RunRng) -> Tensor {
        let a = (normal(rng, (n, 1), DType::F32, &DEV).unwrap() + mean).unwrap();
        Tensor::cat(&[&Tensor::zeros((n, 1), DType::F32, &DEV).unwrap(), &a], 1).unwrap()
    }

    /// Trains a discriminator of `kind` to tell N(0, 1) (x_π) from N(`shift`, 1) (x′) and returns
    /// its estimates on fresh samples: (the kind's estimate, the KL estimate mean f(x_π)).
    fn train_disc(kind: Discrepancy, shift: f64, steps: usize, seed: u64) -> (f64, f64) {
        let mut rng = seeded(seed);
        let mut d = Discriminator::new(
            "f",
            1,
            1,
            &[64, 64],
            kind.spectral_norm(),
            1e-3,
            DType::F32,
            &mut rng,
        )
        .unwrap();
        let b = 256;
        for _ in 0..steps {
            let x_pi = gauss_inputs(b, 0.0, &mut rng);
            let x_p = gauss_inputs(b, shift, &mut rng);
            let x_hat = (kind == Discrepancy::WdGp).then(|| {
                let t = uniform(&mut rng, 0.0, 1.0, (b, 1), DType::F32, &DEV).unwrap();
                let t = Tensor::cat(&[&t, &t], 1).unwrap();
                ((&x_p * &t).unwrap() + (&x_pi * t.affine(-1.0, 1.0).unwrap()).unwrap()).unwrap()
            });
            let gp = Penalty {
                weight: 10.0,
                center: 1.0,
            };
            d.step(kind, &x_pi, &x_p, x_hat.as_ref(), gp).unwrap();
        }
        let n = 20_000;
        let f_pi = d.values(&gauss_inputs(n, 0.0, &mut rng)).unwrap();
        let f_p = d.values(&gauss_inputs(n, shift, &mut rng)).unwrap();
        let (_, est) = disc_loss(kind, &f_pi, &f_p).unwrap();
        (est, scalar(&f_pi.mean_all().unwrap()).unwrap())
    }

    /// JSD(N(0,1), N(μ,1)) by the midpoint rule.
    fn jsd_gauss(mu: f64) -> f64 {
        let (lo, hi, n) = (-12.0, 12.0 + mu, 200_000);
        let h = (hi - lo) / n as f64;
        let pdf = |x: f64| (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt();
        (0..n)
            .map(|i| {
                let x = lo + (i as f64 + 0.5) * h;
                let (p, q) = (pdf(x), pdf(x - mu));
                let m = 0.5 * (p + q);
                0.5 * h * (p * (p / m).ln() + q * (q / m).ln())
            })
            .sum()
    }

    /// Spec §7: the logistic discriminator's estimates approach the analytic JSD (jsd) and
    /// KL(π‖p′) = μ²/2 (rkl reads the same discriminator as a log-ratio).
    #[test]
    fn logistic_discriminator_estimates_jsd_and_kl() {
        let mu = 2.0;
        let (jsd, kl) = train_disc(Discrepancy::Jsd, mu, 1500, 51);
        let want = jsd_gauss(mu);
        eprintln!(
            "jsd: estimate {jsd:.4}, analytic {want:.4}; rkl: KL estimate {kl:.4}, analytic {}",
            mu * mu / 2.0
        );
        assert!((jsd / want - 1.0).abs() < 0.1, "JSD {jsd} vs {want}");
        assert!(
            (kl / (mu * mu / 2.0) - 1.0).abs() < 0.1,
            "KL {kl} vs {}",
            mu * mu / 2.0
        );
    }

    /// Spec §7: the gradient-penalty critic's estimate approaches W1(N(0,1), N(μ,1)) = μ (the
    /// soft penalty lets the slope exceed 1 by μ/(2·10) at the optimum: 1.05 here).
    #[test]
    fn gradient_penalty_critic_estimates_w1() {
        let mu = 1.0;
        let (w1, _) = train_disc(Discrepancy::WdGp, mu, 1000, 61);
        eprintln!("wd-gp: W1 estimate {w1:.4}, analytic {mu}");
        assert!((w1 / mu - 1.0).abs() < 0.1, "wd-gp: W1 {w1} vs {mu}");
    }

    /// Spec §7: the spectrally normalized critic (1-Lipschitz) approaches W1 = μ from below.
    #[test]
    fn spectrally_normalized_critic_estimates_w1() {
        let mu = 1.0;
        let (w1, _) = train_disc(Discrepancy::WdSn, mu, 1000, 61);
        eprintln!("wd-sn: W1 estimate {w1:.4}, analytic {mu}");
        assert!((w1 / mu - 1.0).abs() < 0.1, "wd-sn: W1 {w1} vs {mu}");
    }

    #[test]
    fn hinge_discriminator_separates() {
        let (gap, _) = train_disc(Discrepancy::Hinge, 2.0, 300, 71);
        eprintln!("hinge: mean f(x_π) − mean f(x′) = {gap:.4}");
        assert!(gap > 1.0, "hinge gap {gap}");
    }

    #[test]
    fn config_set_parses_and_rejects() {
        let mut c = ParpiConfig::default();
        c.set("critic", "sql").unwrap();
        c.set("discrepancy", "wd-gp").unwrap();
        c.set("hidden", "64x2").unwrap();
        c.set("lr", "1e-3").unwrap();
        c.set("offline", "true").unwrap();
        c.set("eta", "1e-4").unwrap();
        assert_eq!(c.critic, CriticKind::Sql);
        assert_eq!(c.discrepancy, Discrepancy::WdGp);
        assert_eq!(
            (c.disc_hidden.clone(), c.sac.actor_hidden.clone()),
            (vec![64, 64], vec![64, 64])
        );
        assert_eq!((c.disc_lr, c.bc_lr, c.sac.alpha_lr), (1e-3, 1e-3, 1e-3));
        assert_eq!(c.langevin_step, 1e-4);
        let e = c.set("disc", "kl").unwrap_err().to_string();
        assert!(e.contains("unknown discrepancy `kl`"), "{e}");
        let e = c.set("foo", "1").unwrap_err().to_string();
        assert!(
            e.contains("unknown parpi setting `foo`") && e.contains("langevin_steps"),
            "{e}"
        );
        assert!(c
            .set("langevin_steps", "-1")
            .unwrap_err()
            .to_string()
            .contains("not a count"));
        // `set` stores; validation is once, at build.
        c.set("langevin_step", "1.0").unwrap();
        assert!(c.validate().unwrap_err().to_string().contains("unstable"));
        let d = ParpiConfig::default();
        assert_eq!(
            (
                d.langevin_steps,
                d.langevin_step,
                d.sql_samples,
                d.gp_weight
            ),
            (5, 3e-4, 16, 10.0)
        );
        let json = serde_json::to_string(&c).unwrap();
        assert!(
            json.contains("\"discrepancy\":\"wd-gp\"") && json.contains("\"actor_lr\""),
            "{json}"
        );
        assert_eq!(serde_json::from_str::<ParpiConfig>(&json).unwrap(), c);
    }

    fn small(critic: CriticKind, disc: Discrepancy, offline: bool) -> ParpiConfig {
        let mut c = ParpiConfig {
            critic,
            discrepancy: disc,
            offline,
            disc_hidden: vec![16, 16],
            bc_hidden: vec![16],
            sql_samples: 4,
            ..ParpiConfig::default()
        };
        c.sac.actor_hidden = vec![16, 16];
        c.sac.critic_hidden = vec![16, 16];
        c
    }

    #[test]
    fn save_load_continue_is_exact() {
        for (critic, disc, offline) in [
            (CriticKind::Sac, Discrepancy::WdSn, false),
            (CriticKind::Sql, Discrepancy::WdGp, false),
            (CriticKind::Sac, Discrepancy::Jsd, true),
            (CriticKind::Sql, Discrepancy::Hinge, true),
            (CriticKind::Sac, Discrepancy::Rkl, false),
        ] {
            let c = small(critic, disc, offline);
            let mut a = Parpi::new(c.clone(), &mut seeded(1)).unwrap();
            let mut b = Parpi::new(c, &mut seeded(2)).unwrap();
            check_resume(&mut a, &mut b, OBS_DIM, ACT_DIM, 2, 2);
            assert_eq!(a.updates(), 4);
        }
        // A checkpoint of another variant is refused.
        let a = Parpi::new(
            small(CriticKind::Sac, Discrepancy::WdSn, false),
            &mut seeded(1),
        )
        .unwrap();
        let dir = tempfile::tempdir().unwrap();
        a.save(dir.path()).unwrap();
        let mut b = Parpi::new(
            small(CriticKind::Sql, Discrepancy::WdSn, false),
            &mut seeded(1),
        )
        .unwrap();
        assert!(b.load(dir.path()).is_err());
    }

    /// ParPI's fixed point on a one-state bandit with r = −½ c ‖a − m‖²: the target
    /// exp(Q/α) is (nearly) N(m, α/c) in action space, so with α fixed every discrepancy should
    /// bring the policy's mean action to m and its spread near √(α/c) (the 5-step chain's own
    /// stationary spread is ≈ 0.08 here). The gradient penalty runs one-centered at weight 0.1
    /// and zero-centered at weight 0.01 (zero-centered at 0.1 the critic's slope is too small
    /// against the entropy term: σ_u 0.34). At the spec's weight 10 (a GAN's, where the two laws
    /// differ by O(1); here they differ by a Langevin shift of O(η·K_L·∇Q/α) ≈ 10⁻²) the
    /// penalty's noise steers the critic, and on this bandit the policy drifted to a mean action
    /// of (0.23, −0.97) with σ_u 0.52 — the bang-bang policy the gyroscope runs showed.
    #[test]
    fn every_discrepancy_moves_the_policy_to_the_bandit_optimum() {
        let m = [0.3, -0.2];
        let (c_reward, alpha) = (10.0, 0.05);
        for (disc, gp_center, gp_weight) in [
            (Discrepancy::Jsd, 1.0, 10.0),
            (Discrepancy::Rkl, 1.0, 10.0),
            (Discrepancy::WdSn, 1.0, 10.0),
            (Discrepancy::Hinge, 1.0, 10.0),
            (Discrepancy::WdGp, 1.0, 0.1),
            (Discrepancy::WdGp, 0.0, 0.01),
        ] {
            let mut c = small(CriticKind::Sac, disc, false);
            c.gp_center = gp_center;
            c.gp_weight = gp_weight;
            c.sac.obs_dim = 1;
            c.sac.init_alpha = alpha;
            c.sac.auto_alpha = false;
            c.sac.actor_hidden = vec![32, 32];
            c.sac.critic_hidden = vec![32, 32];
            c.disc_hidden = vec![32, 32];
            let mut rng = seeded(21);
            let mut p = Parpi::new(c, &mut rng).unwrap();
            for _ in 0..3000 {
                p.update(&bandit_batch(128, &m, c_reward, &mut rng), &mut rng)
                    .unwrap();
            }
            let s = Tensor::zeros((1, 1), DType::F32, &Device::Cpu).unwrap();
            let policy = p.core().policy();
            let (mu, log_std) = policy.dist(&policy.mlp().detached(), &s).unwrap();
            let mean = vec_f64(&mu.tanh().unwrap());
            let std_u = vec_f64(&log_std.exp().unwrap());
            let what = match disc {
                Discrepancy::WdGp => format!("ParPI {disc:?} ({gp_weight}·(‖∇f‖ − {gp_center})²)"),
                _ => format!("ParPI {disc:?}"),
            };
            eprintln!(
                "{what} bandit: mean action {mean:.3?} (optimum {m:?}), σ_u {std_u:.3?} (target ≈ {:.3})",
                (alpha / c_reward).sqrt()
            );
            for ((got, want), spread) in mean.iter().zip(m).zip(&std_u) {
                // A 32×2 ReLU critic's peak sits a few hundredths off the true one.
                assert!((got - want).abs() < 0.1, "{what}: mean action {mean:?}");
                assert!(*spread < 0.3, "{what}: σ_u {std_u:?}");
            }
        }
    }

    /// Every variant runs, reports the spec's telemetry, and its Langevin particles improve on
    /// the policy's samples under Q (online, on a learned bandit critic).
    /// With `smoothness`, CAPS's temporal term joins L_π: the update reports the distance D of
    /// the policy it steps (the critic's and discriminator's steps leave the policy as it is).
    #[test]
    fn smoothness_joins_the_policy_loss() {
        let mut c = small(CriticKind::Sac, Discrepancy::Jsd, false);
        c.sac.smoothness = 1.5;
        assert!(c.variant().ends_with("-smooth1.5"), "{}", c.variant());
        let mut p = Parpi::new(c, &mut seeded(3)).unwrap();
        let batch = super::super::kit::testkit::random_batch(32, OBS_DIM, ACT_DIM, &mut seeded(4));
        let bt = p.core.tensors(&batch).unwrap();
        let (term, d) = p.core.temporal_smoothness(&bt.s, &bt.s2).unwrap().unwrap();
        assert!(d > 0.0 && (term.to_scalar::<f32>().unwrap() as f64 - 1.5 * d).abs() < 1e-5);
        let metrics = p.update(&batch, &mut seeded(5)).unwrap();
        let reported = metrics.iter().find(|(k, _)| k == "train/action_change");
        assert!(
            reported.is_some_and(|(_, v)| (v - d).abs() < 1e-6),
            "{reported:?} vs {d}"
        );
    }

    #[test]
    fn updates_report_telemetry_and_particles_gain_q() {
        let m = [0.3, -0.2];
        let mut c = small(CriticKind::Sac, Discrepancy::WdGp, false);
        c.sac.obs_dim = 1;
        c.sac.init_alpha = 0.05;
        c.sac.auto_alpha = false;
        c.langevin_step = 1e-3;
        let mut rng = seeded(5);
        let mut p = Parpi::new(c, &mut rng).unwrap();
        let mut gain = 0.0;
        for i in 0..300 {
            let metrics = p
                .update(&bandit_batch(64, &m, 10.0, &mut rng), &mut rng)
                .unwrap();
            for k in [
                "parpi/disc_loss",
                "parpi/particle_q_gain",
                "parpi/particle_shift",
                "parpi/particle_saturation",
                "alpha",
                "train/critic_loss",
                "train/actor_loss",
                "train/q_mean",
                "train/entropy",
            ] {
                let v = metrics.iter().find(|(n, _)| n == k).map(|(_, v)| *v);
                assert!(v.is_some_and(f64::is_finite), "{k}: {v:?}");
            }
            if i >= 200 {
                gain += metrics
                    .iter()
                    .find(|(n, _)| n == "parpi/particle_q_gain")
                    .unwrap()
                    .1
                    / 100.0;
            }
        }
        eprintln!("ParPI mean particle Q gain over the last 100 updates: {gain:.5}");
        assert!(gain > 0.0, "particles should gain Q: {gain}");
    }
}
