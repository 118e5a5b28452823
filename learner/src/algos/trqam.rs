//! TRQAM — trust-region QAM (spec §3): QAM with no fixed temperature. λ sits inside the SDE
//! (σ_k = g_k/√(κλ) in L_AM, ã_K = −∇_a mean_e Q̄_e with c = 1) so the path-space KL from the
//! reference is controlled, and λ follows projected dual descent to hold the KL at a budget ε:
//!
//! - D̂ = mean_b Σ_k (2h/g_k²)‖v_θ − v_0‖² (the closed-form KL of the per-step Gaussian
//!   transitions, from the adjoint-matching forward values, parameters before the step);
//! - D̄ ← (1 − β)D̄ + β·min(D̂, clip·ε) (β = 0.1, clip = 2, D̄_0 = 0);
//! - λ ← clip(λ + η_λ(D̄ − ε), λ_min, λ_max) (η_λ = 0.01, [0.01, 100], λ_0 = 1), after the step.
//!
//! Variants ([`LambdaMode`]): `internal` (the default, above); `fixed` (λ stays λ_0: QAM with
//! c = 1/(κλ_0); D̂ and D̄ are still tracked); `external` (λ only as a penalty λ·D̂ on v_θ's loss,
//! with gradient, and σ_k = g_k/√κ: the Lagrangian form the TRQAM paper compares against).
//! Everything else — critic, BC, rollout, adjoint, optimizers — is the shared update of
//! [`super::common::AmCore`].

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::registry::AlgoConfig;
use crate::algo::{Algorithm, Metric, Noise};
use crate::error::{invalid, Result};
use crate::export::ExportedPolicy;
use crate::replay::Batch;
use crate::rng::RunRng;

use super::adjoint::{AmConfig, AmCore, AmScales, FixedCritic};
use super::kit::*;

/// Where λ acts (spec §3's ablation).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LambdaMode {
    /// λ inside σ, adapted by the dual step.
    #[default]
    Internal,
    /// λ inside σ, held at `lambda_init`.
    Fixed,
    /// λ as a penalty λ·D̂ on the loss (σ_k = g_k/√κ), adapted by the dual step.
    External,
}

/// TRQAM's configuration: the shared network settings ([`AmConfig`], flattened) and the
/// trust-region settings, with the spec's defaults (ε = 1, κ = 3, β = 0.1, η_λ = 0.01,
/// λ ∈ [0.01, 100], λ_0 = 1, KL clip 2ε). The network defaults (256×3 velocity nets, E = 2
/// critics 256×3 with LayerNorm, ρ = 0.5) are explained at [`AmConfig`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TrqamConfig {
    #[serde(flatten)]
    pub am: AmConfig,
    pub lambda_mode: LambdaMode,
    /// κ, the fixed scale of λ in σ (the official `lam_scale`).
    pub kappa: f64,
    /// ε, the KL budget.
    pub kl_budget: f64,
    /// β, the EMA rate of D̄.
    pub kl_ema: f64,
    /// D̂ is clipped at kl_clip·ε before entering the EMA.
    pub kl_clip: f64,
    /// η_λ, the dual step size.
    pub eta_lambda: f64,
    pub lambda_min: f64,
    pub lambda_max: f64,
    /// λ_0.
    pub lambda_init: f64,
}

impl Default for TrqamConfig {
    fn default() -> Self {
        TrqamConfig {
            am: AmConfig::default(),
            lambda_mode: LambdaMode::Internal,
            kappa: 3.0,
            kl_budget: 1.0,
            kl_ema: 0.1,
            kl_clip: 2.0,
            eta_lambda: 0.01,
            lambda_min: 0.01,
            lambda_max: 100.0,
            lambda_init: 1.0,
        }
    }
}

impl TrqamConfig {
    /// The defaults with `assignments` applied, validated.
    pub fn from_assignments<I: IntoIterator<Item = S>, S: AsRef<str>>(
        assignments: I,
    ) -> Result<Self> {
        let mut c = TrqamConfig::default();
        apply_assignments(&mut c, assignments)?;
        c.validate()?;
        Ok(c)
    }

    pub fn validate(&self) -> Result<()> {
        self.am.validate()?;
        let positive = [
            ("kappa", self.kappa),
            ("kl_budget", self.kl_budget),
            ("kl_clip", self.kl_clip),
            ("lambda_min", self.lambda_min),
        ];
        for (k, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(invalid(format!("{k} must be positive, got {v}")));
            }
        }
        if !(self.kl_ema > 0.0 && self.kl_ema <= 1.0) {
            return Err(invalid(format!(
                "kl_ema must lie in (0, 1], got {}",
                self.kl_ema
            )));
        }
        if !(self.eta_lambda.is_finite() && self.eta_lambda >= 0.0) {
            return Err(invalid(format!(
                "eta_lambda must be ≥ 0, got {}",
                self.eta_lambda
            )));
        }
        if !(self.lambda_max.is_finite()
            && self.lambda_min <= self.lambda_init
            && self.lambda_init <= self.lambda_max)
        {
            return Err(invalid(format!(
                "need lambda_min ≤ lambda_init ≤ lambda_max < ∞, got {} ≤ {} ≤ {}",
                self.lambda_min, self.lambda_init, self.lambda_max
            )));
        }
        Ok(())
    }
}

/// The EMA and projected dual step (spec §3): returns (λ, D̄) after observing the estimate `kl`.
/// In [`LambdaMode::Fixed`] λ is returned unchanged (D̄ still moves).
pub fn dual_step(config: &TrqamConfig, lambda: f64, kl_ema: f64, kl: f64) -> (f64, f64) {
    let clipped = kl.min(config.kl_clip * config.kl_budget);
    let ema = (1.0 - config.kl_ema) * kl_ema + config.kl_ema * clipped;
    let lambda = match config.lambda_mode {
        LambdaMode::Fixed => lambda,
        LambdaMode::Internal | LambdaMode::External => (lambda
            + config.eta_lambda * (ema - config.kl_budget))
            .clamp(config.lambda_min, config.lambda_max),
    };
    (lambda, ema)
}

/// The TRQAM agent.
pub struct Trqam {
    config: TrqamConfig,
    core: AmCore,
    lambda: f64,
    kl_ema: f64,
}

impl Trqam {
    /// Seeded initialization of every network (v_θ and v_0 start as copies of v_ψ), λ = λ_0,
    /// D̄ = 0.
    pub fn new(config: TrqamConfig, rng: &mut RunRng) -> Result<Trqam> {
        config.validate()?;
        let core = AmCore::new(&config.am, rng)?;
        Ok(Trqam {
            lambda: config.lambda_init,
            kl_ema: 0.0,
            config,
            core,
        })
    }

    pub fn config(&self) -> &TrqamConfig {
        &self.config
    }

    /// The networks, targets and optimizers.
    pub fn core(&self) -> &AmCore {
        &self.core
    }

    /// λ, the dual variable (σ uses κλ).
    pub fn lambda(&self) -> f64 {
        self.lambda
    }

    /// D̄, the EMA of the KL estimate.
    pub fn kl_ema(&self) -> f64 {
        self.kl_ema
    }

    fn scales(&self) -> AmScales {
        match self.config.lambda_mode {
            LambdaMode::Internal | LambdaMode::Fixed => AmScales {
                adjoint: 1.0,
                sigma: 1.0 / (self.config.kappa * self.lambda).sqrt(),
                kl_penalty: 0.0,
            },
            LambdaMode::External => AmScales {
                adjoint: 1.0,
                sigma: 1.0 / self.config.kappa.sqrt(),
                kl_penalty: self.lambda,
            },
        }
    }

    /// One BC pretraining step on v_ψ alone (spec §4); telemetry `train/bc_loss`.
    pub fn bc_step(&mut self, batch: &Batch, rng: &mut RunRng) -> Result<Vec<Metric>> {
        self.core.bc_step(batch, rng)
    }

    /// Sets the learning rate of every optimizer (schedules; Adam's moments are kept).
    pub fn set_lr(&mut self, lr: f64) -> Result<()> {
        self.core.set_lr(lr)
    }

    /// Copies v_ψ into v_θ and v_0 after BC pretraining (spec §4).
    pub fn sync_policy_from_bc(&mut self) -> Result<()> {
        self.core.sync_policy_from_bc()
    }

    fn run(
        &mut self,
        batch: &Batch,
        rng: &mut RunRng,
        fixed: Option<FixedCritic<'_>>,
    ) -> Result<Vec<Metric>> {
        let scales = self.scales();
        let out = self.core.update(batch, rng, scales, fixed)?;
        let (lambda, ema) = dual_step(&self.config, self.lambda, self.kl_ema, out.kl);
        self.lambda = lambda;
        self.kl_ema = ema;
        let mut metrics = out.metrics;
        metrics.extend([
            ("trqam/lambda".to_string(), lambda),
            ("trqam/kl".to_string(), out.kl),
            ("trqam/kl_ema".to_string(), ema),
            ("trqam/kl_budget".to_string(), self.config.kl_budget),
            ("trqam/sigma_scale".to_string(), scales.sigma),
        ]);
        Ok(metrics)
    }

    /// An update whose adjoint starts from a given ∇_a Q instead of the learned critic (which is
    /// neither trained nor Polyak-averaged); the dual step runs as usual.
    pub fn update_with_fixed_critic(
        &mut self,
        batch: &Batch,
        critic: FixedCritic<'_>,
        rng: &mut RunRng,
    ) -> Result<Vec<Metric>> {
        self.run(batch, rng, Some(critic))
    }
}

impl Algorithm for Trqam {
    fn name(&self) -> &'static str {
        "trqam"
    }

    fn update(&mut self, batch: &Batch, rng: &mut RunRng) -> Result<Vec<Metric>> {
        self.run(batch, rng, None)
    }

    /// v_θ's ODE sampler; `explore` adds nothing (x₀ ~ N(0, I) is the policy's own noise).
    fn act(
        &mut self,
        observations: &[f32],
        actions: &mut [f32],
        rng: &mut RunRng,
        explore: bool,
    ) -> Result<()> {
        self.core.act(observations, actions, rng, explore)
    }

    fn act_from_noise(
        &mut self,
        observations: &[f32],
        noise: &[f32],
        actions: &mut [f32],
    ) -> Result<()> {
        self.core
            .act_from(observations, actions, Noise::Given(noise))
    }

    fn exported_policy(&self) -> Result<ExportedPolicy> {
        self.core.exported_policy()
    }

    /// L_BC on v_ψ alone ([`Trqam::bc_step`]).
    fn pretrain_step(&mut self, batch: &Batch, rng: &mut RunRng) -> Result<Option<Vec<Metric>>> {
        self.bc_step(batch, rng).map(Some)
    }

    /// v_θ, v_0 ← v_ψ ([`Trqam::sync_policy_from_bc`]).
    fn finish_pretraining(&mut self) -> Result<()> {
        self.sync_policy_from_bc()
    }

    fn save(&self, dir: &Path) -> Result<()> {
        let mut state = serde_json::Map::new();
        state.insert("lambda".into(), f64_to_json(self.lambda));
        state.insert("kl_ema".into(), f64_to_json(self.kl_ema));
        self.core.save(
            dir,
            self.name(),
            &ConfigRecord::of(&self.config, "TRQAM")?,
            state,
        )
    }

    fn load(&mut self, dir: &Path) -> Result<()> {
        let config = ConfigRecord::of(&self.config, "TRQAM")?;
        let v = self
            .core
            .load(dir, self.name(), &config, &["lambda", "kl_ema"])?;
        self.lambda = v[0];
        self.kl_ema = v[1];
        Ok(())
    }
}

impl AlgoConfig for TrqamConfig {
    type Algo = Trqam;
    fn validate(&self) -> Result<()> {
        TrqamConfig::validate(self)
    }
    fn build(self, rng: &mut RunRng) -> Result<Trqam> {
        Trqam::new(self, rng)
    }
    /// λ's mode when it is not the spec's internal one (`-fixed`, `-external`).
    fn variant(&self) -> String {
        match serde_json::to_value(self.lambda_mode) {
            Ok(serde_json::Value::String(mode)) if self.lambda_mode != LambdaMode::Internal => {
                format!("-{mode}")
            }
            _ => String::new(),
        }
    }

    fn update_gflop(&self, batch: usize) -> Option<f64> {
        Some(self.am.update_gflop(batch))
    }
    fn critics(&self) -> Option<usize> {
        Some(self.am.critics)
    }
}

#[cfg(test)]
mod tests {
    use super::super::kit::testkit::am::*;
    use super::*;
    use crate::rng::seeded;

    fn small(mode: &str) -> TrqamConfig {
        TrqamConfig::from_assignments([
            "hidden=32x2".to_string(),
            "critic_hidden=32x2".into(),
            "flow_steps=4".into(),
            "lr=1e-3".into(),
            format!("lambda_mode={mode}"),
            "eta_lambda=0.5".into(),
        ])
        .unwrap()
    }

    /// Spec §7 dual dynamics with synthetic D̂ sequences: the EMA of the clipped estimate, λ up
    /// while D̄ > ε, down while D̄ < ε, never outside [λ_min, λ_max]; `fixed` never moves λ.
    #[test]
    fn dual_step_follows_the_budget_and_stays_in_bounds() {
        let cfg = TrqamConfig {
            kl_budget: 0.5,
            eta_lambda: 0.2,
            lambda_max: 5.0,
            ..TrqamConfig::default()
        };
        // one step by hand: D̂ = 4 is clipped to 2ε = 1; D̄ = 0.1; λ = 1 + 0.2(0.1 − 0.5)
        let (l, e) = dual_step(&cfg, 1.0, 0.0, 4.0);
        assert!(
            (e - 0.1).abs() < 1e-15 && (l - 0.92).abs() < 1e-15,
            "{l} {e}"
        );
        let (mut lam, mut ema) = (1.0, 0.0);
        let mut hit_max = false;
        // over budget for 300 steps
        for i in 0..300 {
            let (l, e) = dual_step(&cfg, lam, ema, 3.0 + (i % 7) as f64);
            assert!(e <= 2.0 * cfg.kl_budget + 1e-12, "the clip bounds D̄");
            if e > cfg.kl_budget {
                assert!(
                    l > lam || l == cfg.lambda_max,
                    "λ rises while D̄ > ε ({lam} → {l})"
                );
            }
            assert!((cfg.lambda_min..=cfg.lambda_max).contains(&l));
            hit_max |= l == cfg.lambda_max;
            (lam, ema) = (l, e);
        }
        assert!(hit_max && (ema - 1.0).abs() < 1e-6, "λ {lam}, D̄ {ema}");
        // under budget
        let mut hit_min = false;
        for i in 0..400 {
            let kl = 0.05 * (i % 3) as f64;
            let (l, e) = dual_step(&cfg, lam, ema, kl);
            assert!((e - (0.9 * ema + 0.1 * kl)).abs() < 1e-15, "the EMA");
            if e < cfg.kl_budget {
                assert!(
                    l < lam || l == cfg.lambda_min,
                    "λ falls while D̄ < ε ({lam} → {l})"
                );
            }
            assert!((cfg.lambda_min..=cfg.lambda_max).contains(&l));
            hit_min |= l == cfg.lambda_min;
            (lam, ema) = (l, e);
        }
        assert!(hit_min, "λ {lam}");
        // at the budget λ rests
        let (l, e) = dual_step(&cfg, 2.0, 0.5, 0.5);
        assert_eq!((l, e), (2.0, 0.5));
        // fixed λ never moves
        let fixed = TrqamConfig {
            lambda_mode: LambdaMode::Fixed,
            ..cfg.clone()
        };
        let (l, e) = dual_step(&fixed, 1.5, 0.9, 3.0);
        assert_eq!(l, 1.5);
        assert!(e > 0.9);
    }

    /// The agent applies exactly that dual step after every update, in every mode, and reports it.
    #[test]
    fn update_runs_the_dual_step_and_reports_it() {
        for mode in ["internal", "fixed", "external"] {
            let cfg = small(mode);
            let mut agent = Trqam::new(cfg.clone(), &mut seeded(2)).unwrap();
            let mut rng = seeded(3);
            let mut data = seeded(4);
            for _ in 0..3 {
                let (l0, e0) = (agent.lambda(), agent.kl_ema());
                let m = agent
                    .update(&random_batch(&mut data, 16).unwrap(), &mut rng)
                    .unwrap();
                let get = |k: &str| {
                    m.iter()
                        .find(|(n, _)| n == k)
                        .unwrap_or_else(|| panic!("{k}"))
                        .1
                };
                let (l, e) = dual_step(&cfg, l0, e0, get("trqam/kl"));
                assert_eq!((agent.lambda(), agent.kl_ema()), (l, e), "{mode}");
                assert_eq!(
                    (
                        get("trqam/lambda"),
                        get("trqam/kl_ema"),
                        get("trqam/kl_budget")
                    ),
                    (l, e, 1.0)
                );
                for k in [
                    "train/critic_loss",
                    "train/bc_loss",
                    "train/am_loss",
                    "train/q_mean",
                    "train/adjoint_norm",
                ] {
                    assert!(get(k).is_finite(), "{mode} {k}");
                }
                let expect_sigma = match mode {
                    "external" => 1.0 / 3f64.sqrt(),
                    _ => 1.0 / (3.0 * l0).sqrt(),
                };
                assert!(
                    (get("trqam/sigma_scale") - expect_sigma).abs() < 1e-15,
                    "{mode}"
                );
            }
            if mode == "fixed" {
                assert_eq!(agent.lambda(), 1.0);
            }
        }
    }

    #[test]
    fn save_load_continue_is_bit_identical() {
        for mode in ["internal", "external"] {
            check_resume(
                &|seed| Trqam::new(small(mode), &mut seeded(seed)).unwrap(),
                &|a: &Trqam| {
                    let mut s = store_bits(a.core());
                    let b = |x: f64| vec![(x.to_bits() >> 32) as u32, x.to_bits() as u32];
                    s.push(("lambda".into(), b(a.lambda())));
                    s.push(("kl_ema".into(), b(a.kl_ema())));
                    s.push(("updates".into(), vec![a.core().updates() as u32]));
                    s
                },
            );
        }
        // a QAM checkpoint is not a TRQAM one
        let q = crate::algos::Qam::new(
            crate::algos::QamConfig::from_assignments([
                "hidden=32x2",
                "critic_hidden=32x2",
                "flow_steps=4",
            ])
            .unwrap(),
            &mut seeded(1),
        )
        .unwrap();
        let dir = tempfile::tempdir().unwrap();
        q.save(dir.path()).unwrap();
        assert!(Trqam::new(small("internal"), &mut seeded(1))
            .unwrap()
            .load(dir.path())
            .is_err());
    }

    /// Runs TRQAM on the bandit (fixed quadratic critic) with budget `eps`; returns the
    /// telemetry of every fine-tuning update.
    fn settle_run(
        k: usize,
        width: usize,
        b: usize,
        bc: usize,
        steps: usize,
        eps: f64,
    ) -> Vec<Vec<crate::algo::Metric>> {
        let mut a = bandit_assignments(k, width);
        a.extend([format!("kl_budget={eps}"), "eta_lambda=0.03".into()]);
        let mut agent =
            Trqam::new(TrqamConfig::from_assignments(a).unwrap(), &mut seeded(1)).unwrap();
        let mut rng = seeded(2);
        pretrain(&mut agent, &mut rng, bc, b, 3e-3);
        fine_tune(&mut agent, &mut rng, steps, b, 1e-3, false)
    }

    /// KL(N(μ, Σ)·exp(cQ) ‖ N(μ, Σ)) of the bandit, and the c where it equals `eps` (bisection).
    fn analytic_c(eps: f64) -> f64 {
        let kl = |c: f64| {
            let (m, s) = tilt(MU0, &sigma0(), M, &P, c);
            kl_gauss(m, &s, MU0, &sigma0())
        };
        let (mut lo, mut hi) = (0.0, 10.0);
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if kl(mid) < eps {
                lo = mid
            } else {
                hi = mid
            }
        }
        0.5 * (lo + hi)
    }

    /// Spec §7: TRQAM settles λ where the KL equals ε. Starting at λ_0 = 1 (KL ≈ 0.07, under the
    /// budget ε = 0.25), λ falls and comes to rest; over the last 100 of 300 updates the KL
    /// estimate averages ε within 10 % and λ stays within ±0.04.
    #[test]
    fn bandit_lambda_settles_where_the_kl_meets_the_budget() {
        let eps = 0.25;
        let hist = settle_run(10, 48, 128, 600, 300, eps);
        let tail = &hist[200..];
        let kl = tail.iter().map(|m| metric(m, "trqam/kl")).sum::<f64>() / tail.len() as f64;
        let lams: Vec<f64> = tail.iter().map(|m| metric(m, "trqam/lambda")).collect();
        let (lmin, lmax) = lams
            .iter()
            .fold((f64::MAX, f64::MIN), |(a, b), &l| (a.min(l), b.max(l)));
        let lam = *lams.last().unwrap();
        let c = analytic_c(eps);
        eprintln!(
            "λ {lam:.3} (range {lmin:.3}..{lmax:.3}), mean D̂ {kl:.3}, D̄ {:.3}; analytic λ* = 1/(κc*) = {:.3}",
            metric(tail.last().unwrap(), "trqam/kl_ema"),
            1.0 / (3.0 * c)
        );
        assert!(
            metric(&hist[0], "trqam/kl") < 0.6 * eps,
            "the run starts under budget"
        );
        assert!((kl / eps - 1.0).abs() < 0.10, "settled KL {kl} vs ε {eps}");
        assert!(lmax - lmin < 0.08, "λ still moving: {lmin}..{lmax}");
        assert!(lam < 0.8, "λ fell from 1 to {lam}");
    }

    /// The same at K = 50 with wider nets and a long BC (the learned reference ≈ π_0; several
    /// minutes): λ settles within 6 % of the analytic λ* = 1/(κc*), KL(π_0·e^{c*Q} ‖ π_0) = ε.
    #[test]
    #[ignore]
    fn bandit_lambda_settles_at_the_analytic_lambda_at_large_k() {
        let eps = 0.25;
        let hist = settle_run(50, 96, 256, 3000, 400, eps);
        let tail = &hist[300..];
        let kl = tail.iter().map(|m| metric(m, "trqam/kl")).sum::<f64>() / tail.len() as f64;
        let lam = metric(tail.last().unwrap(), "trqam/lambda");
        let star = 1.0 / (3.0 * analytic_c(eps));
        eprintln!("λ {lam:.3} vs analytic λ* {star:.3}; mean D̂ {kl:.3}");
        assert!((kl / eps - 1.0).abs() < 0.10, "settled KL {kl} vs ε {eps}");
        assert!((lam / star - 1.0).abs() < 0.06, "λ {lam} vs λ* {star}");
    }

    #[test]
    fn config_keys() {
        let mut c = TrqamConfig::default();
        c.set("lambda_mode", "external").unwrap();
        c.set("kl_budget", "0.25").unwrap();
        assert_eq!((c.lambda_mode, c.kl_budget), (LambdaMode::External, 0.25));
        assert!(c.set("lambda_mode", "sideways").is_err());
        assert!(c.set("inv_temp", "1").is_err());
        assert!(TrqamConfig::from_assignments(["lambda_init=1000"]).is_err());
        assert!(TrqamConfig::from_assignments(["kl_ema=0"]).is_err());
        let d = TrqamConfig::default();
        assert_eq!(
            (
                d.kappa,
                d.kl_budget,
                d.kl_ema,
                d.eta_lambda,
                d.lambda_min,
                d.lambda_max,
                d.lambda_init,
                d.am.discount
            ),
            (3.0, 1.0, 0.1, 0.01, 0.01, 100.0, 1.0, 0.995)
        );
    }
}
