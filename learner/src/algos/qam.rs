//! QAM — Q-learning with adjoint matching (spec §2).
//!
//! Networks: v_ψ (BC flow, trained by L_BC in every update), v_0 (Polyak target of v_ψ, the
//! reference), v_θ (fine-tuned, acts), an ensemble of critics Q with target Q̄. One update runs
//! the critic step, L_BC, the memoryless controlled rollout, the lean adjoint from
//! ã_K = −c·∇_a mean_e Q̄_e(s, clip X_K) (c = `inv_temp`) and L_AM with σ_k = g_k, then one
//! backward pass and three Adam steps (see [`super::common`] for why three) and the Polyak
//! updates of Q̄ and v_0. The optimum tilts the reference: π*(a|s) ∝ π_0(a|s)·exp(c·Q(s,a)).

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

/// QAM's configuration: the shared network settings ([`AmConfig`], flattened: its keys are
/// QAM's keys) and the temperature.
///
/// `inv_temp` = 0.3 is the spec's starting point ("tune per task"): the tilt exp(c·Q) with Q in
/// the gyroscope's reward units of ≈ −1…0 per step (returns of tens) is strong already at 0.3.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct QamConfig {
    #[serde(flatten)]
    pub am: AmConfig,
    /// c in ã_K = −c·∇_a Q̄.
    pub inv_temp: f64,
}

impl Default for QamConfig {
    fn default() -> Self {
        QamConfig {
            am: AmConfig::default(),
            inv_temp: 0.3,
        }
    }
}

impl QamConfig {
    /// The defaults with `assignments` applied, validated.
    pub fn from_assignments<I: IntoIterator<Item = S>, S: AsRef<str>>(
        assignments: I,
    ) -> Result<Self> {
        let mut c = QamConfig::default();
        apply_assignments(&mut c, assignments)?;
        c.validate()?;
        Ok(c)
    }

    pub fn validate(&self) -> Result<()> {
        self.am.validate()?;
        if !(self.inv_temp.is_finite() && self.inv_temp >= 0.0) {
            return Err(invalid(format!(
                "inv_temp must be ≥ 0, got {}",
                self.inv_temp
            )));
        }
        Ok(())
    }
}

/// The QAM agent.
pub struct Qam {
    config: QamConfig,
    core: AmCore,
}

impl Qam {
    /// Seeded initialization of every network (v_θ and v_0 start as copies of v_ψ).
    pub fn new(config: QamConfig, rng: &mut RunRng) -> Result<Qam> {
        config.validate()?;
        let core = AmCore::new(&config.am, rng)?;
        Ok(Qam { config, core })
    }

    pub fn config(&self) -> &QamConfig {
        &self.config
    }

    /// The networks, targets and optimizers.
    pub fn core(&self) -> &AmCore {
        &self.core
    }

    fn scales(&self) -> AmScales {
        AmScales {
            adjoint: self.config.inv_temp,
            sigma: 1.0,
            kl_penalty: 0.0,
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

    /// Copies v_ψ into v_θ and v_0 after BC pretraining.
    pub fn sync_policy_from_bc(&mut self) -> Result<()> {
        self.core.sync_policy_from_bc()
    }

    /// An update whose adjoint starts from a given ∇_a Q instead of the learned critic (which is
    /// neither trained nor Polyak-averaged): the bandit tilting check of spec §7.
    pub fn update_with_fixed_critic(
        &mut self,
        batch: &Batch,
        critic: FixedCritic<'_>,
        rng: &mut RunRng,
    ) -> Result<Vec<Metric>> {
        let scales = self.scales();
        Ok(self.core.update(batch, rng, scales, Some(critic))?.metrics)
    }
}

impl Algorithm for Qam {
    fn name(&self) -> &'static str {
        "qam"
    }

    fn update(&mut self, batch: &Batch, rng: &mut RunRng) -> Result<Vec<Metric>> {
        let scales = self.scales();
        Ok(self.core.update(batch, rng, scales, None)?.metrics)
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

    /// L_BC on v_ψ alone ([`Qam::bc_step`]).
    fn pretrain_step(&mut self, batch: &Batch, rng: &mut RunRng) -> Result<Option<Vec<Metric>>> {
        self.bc_step(batch, rng).map(Some)
    }

    /// v_θ, v_0 ← v_ψ ([`Qam::sync_policy_from_bc`]).
    fn finish_pretraining(&mut self) -> Result<()> {
        self.sync_policy_from_bc()
    }

    fn save(&self, dir: &Path) -> Result<()> {
        self.core.save(
            dir,
            self.name(),
            &ConfigRecord::of(&self.config, "QAM")?,
            serde_json::Map::new(),
        )
    }

    fn load(&mut self, dir: &Path) -> Result<()> {
        let config = ConfigRecord::of(&self.config, "QAM")?;
        self.core.load(dir, self.name(), &config, &[])?;
        Ok(())
    }
}

impl AlgoConfig for QamConfig {
    type Algo = Qam;
    fn validate(&self) -> Result<()> {
        QamConfig::validate(self)
    }
    fn build(self, rng: &mut RunRng) -> Result<Qam> {
        Qam::new(self, rng)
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
    use crate::rng::{normal, seeded};
    use candle_core::{DType, Device};

    pub(crate) fn small() -> QamConfig {
        QamConfig::from_assignments([
            "hidden=32x2",
            "critic_hidden=32x2",
            "flow_steps=4",
            "lr=1e-3",
            "inv_temp=0.5",
        ])
        .unwrap()
    }

    /// The update's critic loss is Σ_e mean_b (Q_e(s,a) − y)², y = r + γ(1 − d)(mean − ρ·std)
    /// of Q̄ at a′ = clip(ODE of v_θ at s′ from the first x₀ drawn), recomputed here by hand
    /// from the networks before the update; all telemetry keys are present and finite.
    #[test]
    fn critic_loss_and_telemetry() {
        let mut agent = Qam::new(small(), &mut seeded(3)).unwrap();
        let batch = random_batch(&mut seeded(4), 16).unwrap();
        let mut rng = seeded(5);
        let mut probe = rng.clone();
        let core = agent.core();
        let x0 = normal(&mut probe, (16, 2), DType::F32, &Device::Cpu).unwrap();
        let a2 = crate::flow::sample_actions(
            &core.policy().net().detached(),
            &batch.next_observations,
            &x0,
            4,
        )
        .unwrap();
        let q2: Vec<Vec<f32>> = core
            .critic_target()
            .detached()
            .forward_cat(&[&batch.next_observations, &a2])
            .unwrap()
            .squeeze(2)
            .unwrap()
            .to_vec2()
            .unwrap();
        let q: Vec<Vec<f32>> = core
            .critic()
            .forward_cat(&[&batch.observations, &batch.actions])
            .unwrap()
            .squeeze(2)
            .unwrap()
            .to_vec2()
            .unwrap();
        let r: Vec<f32> = batch.rewards.to_vec1().unwrap();
        let d: Vec<f32> = batch.terminals.to_vec1().unwrap();
        let mut expect = 0.0f64;
        for qe in &q {
            for i in 0..16 {
                let (a, b) = (q2[0][i] as f64, q2[1][i] as f64);
                let target = (a + b) / 2.0 - 0.5 * (a - b).abs() / 2.0;
                let y = r[i] as f64 + 0.995 * (1.0 - d[i] as f64) * target;
                expect += (qe[i] as f64 - y).powi(2) / 16.0;
            }
        }
        let metrics = agent.update(&batch, &mut rng).unwrap();
        let get = |k: &str| {
            metrics
                .iter()
                .find(|(n, _)| n == k)
                .unwrap_or_else(|| panic!("{k}"))
                .1
        };
        let got = get("train/critic_loss");
        assert!(
            (got - expect).abs() < 1e-4 * expect.max(1.0),
            "L_Q {got} vs {expect}"
        );
        for k in [
            "train/critic_loss",
            "train/bc_loss",
            "train/am_loss",
            "train/q_mean",
            "train/adjoint_norm",
        ] {
            assert!(get(k).is_finite(), "{k}");
        }
        assert!(get("train/am_loss") > 0.0 && get("train/adjoint_norm") > 0.0);
        assert_eq!(agent.core().updates(), 1);
        // bad batches are errors, not panics
        let mut bad = batch.clone();
        bad.actions = bad.actions.narrow(1, 0, 1).unwrap();
        assert!(agent.update(&bad, &mut rng).is_err());
        let mut out = vec![0.0f32; 3];
        assert!(agent.act(&[0.0; 18], &mut out, &mut rng, false).is_err());
    }

    /// Spec §7 exactness of checkpoints: save → load → continue is bit-identical to continuing.
    #[test]
    fn save_load_continue_is_bit_identical() {
        check_resume(
            &|seed| Qam::new(small(), &mut seeded(seed)).unwrap(),
            &|a: &Qam| store_bits(a.core()),
        );
        // a checkpoint continues only the configuration that wrote it
        let mut a = Qam::new(small(), &mut seeded(1)).unwrap();
        let dir = tempfile::tempdir().unwrap();
        a.save(dir.path()).unwrap();
        let mut other = small();
        other.inv_temp = 0.25;
        assert!(Qam::new(other, &mut seeded(1))
            .unwrap()
            .load(dir.path())
            .is_err());
        a.load(dir.path()).unwrap();
    }

    #[test]
    fn config_keys() {
        let mut c = QamConfig::default();
        c.set("inv_temp", "0.7").unwrap();
        c.set("hidden", "128x2").unwrap();
        assert_eq!((c.inv_temp, c.am.hidden.clone()), (0.7, vec![128, 128]));
        assert!(c.set("lambda_mode", "fixed").is_err());
        assert!(QamConfig::from_assignments(["inv_temp=-1"]).is_err());
        assert!(QamConfig::from_assignments(["flow_steps=0"]).is_err());
        let d = QamConfig::default();
        assert_eq!(
            (d.am.hidden.clone(), d.am.critics, d.am.rho, d.am.flow_steps),
            (vec![256; 3], 2, 0.5, 10)
        );
    }

    /// Fine-tunes a BC-pretrained bandit agent against the fixed quadratic critic and returns
    /// (reference ODE moments, fine-tuned ODE moments).
    fn tilt_run(
        k: usize,
        width: usize,
        bc: usize,
        am: usize,
        b: usize,
    ) -> (([f64; 2], M2), ([f64; 2], M2)) {
        let mut a = bandit_assignments(k, width);
        a.push("inv_temp=1".into());
        let mut agent = Qam::new(QamConfig::from_assignments(a).unwrap(), &mut seeded(1)).unwrap();
        let mut rng = seeded(2);
        pretrain(&mut agent, &mut rng, bc, b, 3e-3);
        let reference = ode_moments(agent.core().reference().net(), k, 8192, 5);
        fine_tune(&mut agent, &mut rng, am, b, 2e-3, true);
        let tuned = ode_moments(agent.core().policy().net(), k, 8192, 6);
        (reference, tuned)
    }

    /// Spec §7 tilting, fast version (K = 10, a few seconds): π_0 = N(μ_0, Σ_0) learned by BC,
    /// Q(a) = −½(a−m)ᵀP(a−m) fixed, c = 1. The tilted target of the reference *as sampled*
    /// (K-step Euler of the learned v_0, whose spread is below Σ_0 at K = 10) is the Gaussian
    /// with precision Σ̂_0⁻¹ + cP; the fine-tuned ODE must move the mean that way by the right
    /// amount (within 15 % of the shift) and shrink the variances to the target's (within 15 %).
    #[test]
    fn bandit_tilting_moves_the_flow_to_the_tilted_gaussian() {
        let ((rm, rc), (fm, fc)) = tilt_run(10, 48, 600, 200, 128);
        let (tm, tc) = tilt(rm, &rc, M, &P, 1.0);
        eprintln!("reference {rm:.4?} {rc:.4?}\ntarget {tm:.4?} {tc:.4?}\ntuned {fm:.4?} {fc:.4?}");
        for i in 0..2 {
            let shift = (fm[i] - rm[i]) / (tm[i] - rm[i]);
            assert!(
                (shift - 1.0).abs() < 0.15,
                "mean {i}: moved {shift:.3} of the way"
            );
            let var = fc[i][i] / tc[i][i];
            assert!(
                (var - 1.0).abs() < 0.15,
                "variance {i}: {var:.3} of the target's"
            );
        }
    }

    /// Spec §7 tilting against the analytic moments of N(μ_0, Σ_0)·exp(cQ) (K = 50, wider nets,
    /// long BC so the learned reference is close to π_0 itself; several minutes): mean shift and
    /// variances within 5 %, mean within 0.01.
    #[test]
    #[ignore]
    fn bandit_tilting_matches_the_analytic_tilt_at_large_k() {
        let ((rm, rc), (fm, fc)) = tilt_run(50, 96, 3000, 400, 256);
        let (tm, tc) = tilt(MU0, &sigma0(), M, &P, 1.0);
        eprintln!(
            "reference {rm:.4?} {rc:.4?}\nanalytic {tm:.4?} {tc:.4?}\ntuned {fm:.4?} {fc:.4?}"
        );
        for i in 0..2 {
            let shift = (fm[i] - MU0[i]) / (tm[i] - MU0[i]);
            assert!(
                (shift - 1.0).abs() < 0.05,
                "mean {i}: moved {shift:.3} of the way"
            );
            assert!(
                (fm[i] - tm[i]).abs() < 0.01,
                "mean {i}: {} vs {}",
                fm[i],
                tm[i]
            );
            let var = fc[i][i] / tc[i][i];
            assert!(
                (var - 1.0).abs() < 0.05,
                "variance {i}: {var:.3} of the analytic"
            );
        }
    }

    /// Cost of one update at the default sizes (spec §8: B = 256, K = 10, 256×3, E = 2); run with
    /// `--ignored --nocapture` (release for the real number).
    #[test]
    #[ignore]
    fn bench_update_default_size() {
        let mut agent = Qam::new(QamConfig::default(), &mut seeded(1)).unwrap();
        let mut rng = seeded(2);
        let mut data = seeded(3);
        let batch = random_batch(&mut data, 256).unwrap();
        agent.update(&batch, &mut rng).unwrap();
        let n = 10;
        let t = std::time::Instant::now();
        for _ in 0..n {
            agent.update(&batch, &mut rng).unwrap();
        }
        eprintln!(
            "QAM update, B = 256, K = 10, 256×3, E = 2: {:.1} ms",
            t.elapsed().as_secs_f64() * 1e3 / n as f64
        );
    }
}
