//! The flow policy of spec §1: a velocity field v(s, x, τ), its Euler ODE sampler (how every
//! flow agent acts and is evaluated), and the behaviour-cloning flow-matching loss L_BC.
//!
//! - v(s, x, τ) is an [`Mlp`] on the concatenation [s; x; τ] (τ as one scalar column) → R^d.
//! - Acting: x₀ ~ N(0, I); x_{k+1} = x_k + h·v(s, x_k, τ_k), τ_k = k·h, h = 1/K, k = 0..K−1;
//!   a = clip(x_K, −1, 1). Deterministic given x₀, which the caller draws from the run's RNG.
//! - L_BC: t ~ U[0, 1], x₀ ~ N(0, I), x_t = (1 − t)x₀ + t·a,
//!   L_BC = mean_b ‖v(s, x_t, t) − (a − x₀)‖² / d.
//!
//! Everything is batched over rows: one forward of B rows per ODE step.
//! Functions take [`MlpWeights`]: tracked weights for losses, detached ones for acting and for
//! rollouts that need no parameter gradient.

use candle_core::{DType, Device, Tensor};
use gyro_sim::{Policy, PolicyInput, SimError, ACT_DIM, OBS_DIM};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::error::{ensure, Context, Result};
use crate::nn::{Activation, Init, Mlp, MlpConfig, MlpWeights};
use crate::params::ParamStore;
use crate::rng::{normal, uniform, RunRng};

/// Shape of a flow policy.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FlowConfig {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub hidden: Vec<usize>,
    pub activation: Activation,
    pub layer_norm: bool,
    pub init: Init,
    /// K, the number of Euler steps of the sampler.
    pub steps: usize,
}

impl Default for FlowConfig {
    fn default() -> Self {
        FlowConfig {
            obs_dim: OBS_DIM,
            act_dim: ACT_DIM,
            hidden: vec![256, 256, 256],
            activation: Activation::Gelu,
            layer_norm: false,
            init: Init::GlorotUniform,
            steps: 10,
        }
    }
}

impl FlowConfig {
    /// The velocity network's MLP: [s; x; τ] (obs + act + 1 inputs) → act.
    pub fn mlp_config(&self) -> MlpConfig {
        MlpConfig {
            input_dim: self.obs_dim + self.act_dim + 1,
            hidden: self.hidden.clone(),
            output_dim: self.act_dim,
            activation: self.activation,
            layer_norm: self.layer_norm,
            init: self.init,
        }
    }

    pub fn validate(&self) -> Result<()> {
        ensure!(self.steps >= 1, "a flow needs at least one ODE step");
        ensure!(
            self.obs_dim >= 1 && self.act_dim >= 1,
            "flow dimensions must be positive"
        );
        self.mlp_config().validate()
    }
}

/// A flow policy: its configuration and velocity network.
pub struct FlowPolicy {
    config: FlowConfig,
    net: Mlp,
}

impl FlowPolicy {
    /// Creates the velocity network in `store` under `prefix`, initialized from `rng`.
    pub fn new<R: Rng + ?Sized>(
        store: &mut ParamStore,
        prefix: &str,
        config: &FlowConfig,
        rng: &mut R,
    ) -> Result<FlowPolicy> {
        config.validate()?;
        Ok(FlowPolicy {
            config: config.clone(),
            net: Mlp::new(store, prefix, &config.mlp_config(), rng)?,
        })
    }

    /// The same policy on the same-named parameters of another store (target v₀, checkpoints).
    pub fn bind(&self, store: &ParamStore) -> Result<FlowPolicy> {
        Ok(FlowPolicy {
            config: self.config.clone(),
            net: self.net.bind(store)?,
        })
    }

    pub fn config(&self) -> &FlowConfig {
        &self.config
    }

    pub fn net(&self) -> &Mlp {
        &self.net
    }

    /// Actions for observations `s` [B, obs] from noise `x0` [B, act] (no graph is built).
    pub fn act(&self, s: &Tensor, x0: &Tensor) -> Result<Tensor> {
        sample_actions(&self.net.detached(), s, x0, self.config.steps)
    }

    /// The sampler as an exportable description: K Euler steps of the velocity network.
    pub fn exported_graph(&self) -> Result<crate::export::PolicyGraph> {
        Ok(crate::export::PolicyGraph::EulerFlow {
            velocity: crate::export::Network::from_weights(&self.net.detached())?,
            steps: self.config.steps,
        })
    }
}

/// A [B, 1] column holding τ.
pub fn time_column(tau: f64, rows: usize, dtype: DType, device: &Device) -> Result<Tensor> {
    Tensor::zeros((rows, 1), dtype, device)
        .and_then(|z| z.affine(1.0, tau))
        .ctx("time column")
}

/// v(s, x, τ) for s [B, obs], x [B, act], τ [B, 1] → [B, act].
pub fn velocity(w: &MlpWeights, s: &Tensor, x: &Tensor, tau: &Tensor) -> Result<Tensor> {
    let b = x.dims().first().copied().unwrap_or(0);
    ensure!(
        s.rank() == 2 && x.rank() == 2 && s.dims()[0] == b && tau.dims() == [b, 1],
        "velocity: s {:?}, x {:?} and τ {:?} must be [B, ·], [B, ·], [B, 1]",
        s.dims(),
        x.dims(),
        tau.dims()
    );
    w.forward_cat(&[s, x, tau])
}

/// v(s, x, τ) with the record of the pass for a later parameter backward
/// ([`MlpWeights::backward`]). Pass detached weights.
pub fn velocity_taped(
    w: &MlpWeights,
    s: &Tensor,
    x: &Tensor,
    tau: &Tensor,
) -> Result<(Tensor, crate::nn::Tape)> {
    let b = x.dims().first().copied().unwrap_or(0);
    ensure!(
        s.rank() == 2 && x.rank() == 2 && s.dims()[0] == b && tau.dims() == [b, 1],
        "velocity: s {:?}, x {:?} and τ {:?} must be [B, ·], [B, ·], [B, 1]",
        s.dims(),
        x.dims(),
        tau.dims()
    );
    w.forward_taped(&crate::nn::concat_inputs(&[s, x, tau])?)
}

/// v(s, x, τ) and the vector–Jacobian product cᵀ·∂v/∂x (the lean adjoint's step, spec §2.4), by
/// the hand-written reverse pass of [`MlpWeights::vjp`]: no weight gradient is computed. Pass
/// detached weights.
pub fn velocity_vjp(
    w: &MlpWeights,
    s: &Tensor,
    x: &Tensor,
    tau: &Tensor,
    cotangent: &Tensor,
) -> Result<(Tensor, Tensor)> {
    let b = x.dims().first().copied().unwrap_or(0);
    ensure!(
        s.rank() == 2 && x.rank() == 2 && s.dims()[0] == b && tau.dims() == [b, 1],
        "velocity_vjp: s {:?}, x {:?} and τ {:?} must be [B, ·], [B, ·], [B, 1]",
        s.dims(),
        x.dims(),
        tau.dims()
    );
    let input = crate::nn::concat_inputs(&[s, x, tau])?;
    let (v, g) = w.vjp(&input, cotangent)?;
    let gx = g
        .narrow(1, s.dims()[1], x.dims()[1])
        .ctx("input gradient of x")?;
    Ok((v, gx))
}

/// x_K of the Euler ODE from x₀, unclipped.
pub fn ode_integrate(w: &MlpWeights, s: &Tensor, x0: &Tensor, steps: usize) -> Result<Tensor> {
    ensure!(steps >= 1, "the ODE needs at least one step");
    let h = 1.0 / steps as f64;
    let rows = x0.dims().first().copied().unwrap_or(0);
    let mut x = x0.clone();
    for k in 0..steps {
        let tau = time_column(k as f64 * h, rows, x0.dtype(), x0.device())?;
        let v = velocity(w, s, &x, &tau)?;
        x = (x + (v * h).ctx("ODE step")?).with_ctx(|| format!("ODE step {k}"))?;
    }
    Ok(x)
}

/// clip(x, −1, 1).
pub fn clip_action(x: &Tensor) -> Result<Tensor> {
    x.clamp(-1.0, 1.0).ctx("clipping actions")
}

/// The acting rule: a = clip(x_K, −1, 1).
pub fn sample_actions(w: &MlpWeights, s: &Tensor, x0: &Tensor, steps: usize) -> Result<Tensor> {
    clip_action(&ode_integrate(w, s, x0, steps)?)
}

/// L_BC for data (s, a) [B, obs], [B, d] with the given noise x₀ [B, d] and times t [B, 1].
pub fn bc_loss(w: &MlpWeights, s: &Tensor, a: &Tensor, x0: &Tensor, t: &Tensor) -> Result<Tensor> {
    ensure!(
        a.dims() == x0.dims() && a.rank() == 2,
        "L_BC: actions {:?} and noise {:?} must both be [B, d]",
        a.dims(),
        x0.dims()
    );
    let xt = x0
        .broadcast_mul(&t.affine(-1.0, 1.0).ctx("1 − t")?)
        .and_then(|p| p + a.broadcast_mul(t)?)
        .ctx("x_t = (1 − t)x₀ + t·a")?;
    let target = (a - x0).ctx("a − x₀")?;
    let v = velocity(w, s, &xt, t)?;
    // mean_b ‖·‖² / d = mean over all B·d elements
    (v - target)
        .and_then(|d| d.sqr())
        .and_then(|d| d.mean_all())
        .ctx("L_BC")
}

/// L_BC with t ~ U[0, 1] and x₀ ~ N(0, I) drawn from `rng`.
pub fn bc_loss_sampled<R: Rng + ?Sized>(
    w: &MlpWeights,
    s: &Tensor,
    a: &Tensor,
    rng: &mut R,
) -> Result<Tensor> {
    let (b, d) = a.dims2().ctx("L_BC actions")?;
    let x0 = normal(rng, (b, d), a.dtype(), a.device())?;
    let t = uniform(rng, 0.0, 1.0, (b, 1), a.dtype(), a.device())?;
    bc_loss(w, s, a, &x0, &t)
}

/// A flow policy acting in the simulator through [`gyro_sim::Policy`], drawing x₀ from its own
/// seeded RNG (so a seeded evaluation is reproducible).
pub struct FlowActor {
    name: String,
    policy: FlowPolicy,
    rng: RunRng,
    device: Device,
}

impl FlowActor {
    pub fn new(name: &str, policy: FlowPolicy, rng: RunRng, device: &Device) -> FlowActor {
        FlowActor {
            name: name.to_string(),
            policy,
            rng,
            device: device.clone(),
        }
    }

    fn act_inner(&mut self, input: &PolicyInput<'_>, actions: &mut [f32]) -> Result<()> {
        let n = input.len();
        let (od, ad) = (self.policy.config.obs_dim, self.policy.config.act_dim);
        ensure!(
            input.observations.len() == n * od && actions.len() == n * ad,
            "{} observations and {} action slots for {n} instances",
            input.observations.len(),
            actions.len()
        );
        let dtype = self.policy.net.detached().dtype();
        let s = Tensor::from_slice(input.observations, (n, od), &self.device)
            .and_then(|s| s.to_dtype(dtype))
            .ctx("observations")?;
        let x0 = normal(&mut self.rng, (n, ad), dtype, &self.device)?;
        let a: Vec<f32> = self
            .policy
            .act(&s, &x0)?
            .to_dtype(DType::F32)
            .and_then(|a| a.flatten_all())
            .and_then(|a| a.to_vec1())
            .ctx("reading actions")?;
        actions.copy_from_slice(&a);
        Ok(())
    }
}

impl Policy for FlowActor {
    fn name(&self) -> String {
        self.name.clone()
    }

    fn act(
        &mut self,
        input: &PolicyInput<'_>,
        actions: &mut [f32],
    ) -> std::result::Result<(), SimError> {
        self.act_inner(input, actions)
            .map_err(|e| SimError::Policy {
                policy: self.name.clone(),
                message: e.to_string(),
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optim::{Adam, AdamConfig};
    use crate::rng::seeded;

    fn vec_f64(t: &Tensor) -> Vec<f64> {
        t.to_dtype(DType::F64)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    }

    fn small(obs: usize, act: usize) -> (ParamStore, FlowPolicy) {
        let mut store = ParamStore::new(DType::F64, &Device::Cpu).unwrap();
        let cfg = FlowConfig {
            obs_dim: obs,
            act_dim: act,
            hidden: vec![16, 16],
            steps: 10,
            ..FlowConfig::default()
        };
        let p = FlowPolicy::new(&mut store, "flow", &cfg, &mut seeded(1)).unwrap();
        (store, p)
    }

    /// Sets the output layer to v ≡ c (zero weights, bias c).
    fn constant_velocity(store: &ParamStore, c: &[f64]) {
        let w = store.get("flow.2.weight").unwrap();
        w.set(&w.as_tensor().zeros_like().unwrap()).unwrap();
        store
            .get("flow.2.bias")
            .unwrap()
            .set(&Tensor::new(c, &Device::Cpu).unwrap())
            .unwrap();
    }

    #[test]
    fn ode_of_a_constant_field_is_a_shift_and_actions_are_clipped() {
        let (store, p) = small(3, 2);
        constant_velocity(&store, &[0.25, -2.0]);
        let dev = Device::Cpu;
        let s = normal(&mut seeded(2), (4, 3), DType::F64, &dev).unwrap();
        let x0 = Tensor::new(&[[0.0f64, 0.5], [0.9, 0.0], [-0.5, 3.0], [0.1, 1.5]], &dev).unwrap();
        let xk = vec_f64(&ode_integrate(&p.net().detached(), &s, &x0, 10).unwrap());
        let a = vec_f64(&p.act(&s, &x0).unwrap());
        for (i, x) in vec_f64(&x0).iter().enumerate() {
            let expect = x + if i % 2 == 0 { 0.25 } else { -2.0 };
            assert!((xk[i] - expect).abs() < 1e-12, "{i}: {} vs {expect}", xk[i]);
            assert!((a[i] - expect.clamp(-1.0, 1.0)).abs() < 1e-12);
        }
    }

    #[test]
    fn sampler_is_deterministic_given_x0_and_rows_are_independent() {
        let (_store, p) = small(3, 2);
        let dev = Device::Cpu;
        let s = normal(&mut seeded(3), (6, 3), DType::F64, &dev).unwrap();
        let x0 = normal(&mut seeded(4), (6, 2), DType::F64, &dev).unwrap();
        let a1 = vec_f64(&p.act(&s, &x0).unwrap());
        let a2 = vec_f64(&p.act(&s, &x0).unwrap());
        assert_eq!(a1, a2);
        for r in [0usize, 5] {
            let ar = vec_f64(
                &p.act(&s.narrow(0, r, 1).unwrap(), &x0.narrow(0, r, 1).unwrap())
                    .unwrap(),
            );
            assert!((ar[0] - a1[2 * r]).abs() < 1e-12 && (ar[1] - a1[2 * r + 1]).abs() < 1e-12);
        }
        let x0b = normal(&mut seeded(5), (6, 2), DType::F64, &dev).unwrap();
        assert_ne!(a1, vec_f64(&p.act(&s, &x0b).unwrap()));
        assert!(p.act(&s, &x0.narrow(0, 0, 5).unwrap()).is_err());
    }

    #[test]
    fn velocity_vjp_is_the_x_part_of_the_input_gradient() {
        let (_store, p) = small(3, 2);
        let dev = Device::Cpu;
        let mut rng = seeded(8);
        let s = normal(&mut rng, (4, 3), DType::F64, &dev).unwrap();
        let x = normal(&mut rng, (4, 2), DType::F64, &dev).unwrap();
        let tau = time_column(0.3, 4, DType::F64, &dev).unwrap();
        let c = normal(&mut rng, (4, 2), DType::F64, &dev).unwrap();
        let w = p.net().detached();
        let (v, gx) = velocity_vjp(&w, &s, &x, &tau, &c).unwrap();
        assert_eq!(vec_f64(&v), vec_f64(&velocity(&w, &s, &x, &tau).unwrap()));
        let xv = candle_core::Var::from_tensor(&x).unwrap();
        let auto = velocity(&w, &s, xv.as_tensor(), &tau)
            .unwrap()
            .mul(&c)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let expect = vec_f64(auto.get(xv.as_tensor()).unwrap());
        for (a, b) in vec_f64(&gx).iter().zip(&expect) {
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
        assert!(velocity_vjp(&w, &s, &x, &tau, &c.narrow(1, 0, 1).unwrap()).is_err());
    }

    #[test]
    fn bc_loss_matches_its_definition() {
        let (_store, p) = small(3, 2);
        let dev = Device::Cpu;
        let mut rng = seeded(6);
        let s = normal(&mut rng, (5, 3), DType::F64, &dev).unwrap();
        let a = uniform(&mut rng, -1.0, 1.0, (5, 2), DType::F64, &dev).unwrap();
        let x0 = normal(&mut rng, (5, 2), DType::F64, &dev).unwrap();
        let t = uniform(&mut rng, 0.0, 1.0, (5, 1), DType::F64, &dev).unwrap();
        let w = p.net().weights();
        let loss = bc_loss(&w, &s, &a, &x0, &t)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap();
        // by hand, row by row
        let (av, xv, tv) = (vec_f64(&a), vec_f64(&x0), vec_f64(&t));
        let mut total = 0.0;
        for b in 0..5 {
            let xt: Vec<f64> = (0..2)
                .map(|j| (1.0 - tv[b]) * xv[2 * b + j] + tv[b] * av[2 * b + j])
                .collect();
            let xt = Tensor::from_vec(xt, (1, 2), &dev).unwrap();
            let tb = Tensor::from_vec(vec![tv[b]], (1, 1), &dev).unwrap();
            let v = vec_f64(&velocity(&w, &s.narrow(0, b, 1).unwrap(), &xt, &tb).unwrap());
            for j in 0..2 {
                let d = v[j] - (av[2 * b + j] - xv[2 * b + j]);
                total += d * d / 2.0;
            }
        }
        assert!(
            (loss - total / 5.0).abs() < 1e-12,
            "{loss} vs {}",
            total / 5.0
        );
        // and it has parameter gradients
        let l = bc_loss(&w, &s, &a, &x0, &t).unwrap();
        assert!(l
            .backward()
            .unwrap()
            .get(&p.net().weights().layers()[0].w)
            .is_some());
    }

    /// Trains a 1-D flow on N(μ, σ²) with linearly decaying lr; returns the policy.
    fn train_toy(
        mu: f64,
        sigma: f64,
        batch: usize,
        steps: usize,
        lr: f64,
        seed: u64,
    ) -> FlowPolicy {
        let dev = Device::Cpu;
        let mut rng = seeded(seed);
        let mut store = ParamStore::cpu_f32();
        let cfg = FlowConfig {
            obs_dim: 1,
            act_dim: 1,
            hidden: vec![64, 64],
            steps: 10,
            ..FlowConfig::default()
        };
        let p = FlowPolicy::new(&mut store, "bc", &cfg, &mut rng).unwrap();
        let mut adam = Adam::new(&store, AdamConfig::default().with_lr(lr)).unwrap();
        let s = Tensor::zeros((batch, 1), DType::F32, &dev).unwrap();
        for i in 0..steps {
            adam.set_lr(lr * (1.0 - i as f64 / steps as f64)).unwrap();
            let a = (normal(&mut rng, (batch, 1), DType::F32, &dev).unwrap() * sigma)
                .unwrap()
                .affine(1.0, mu)
                .unwrap();
            let loss = bc_loss_sampled(&p.net().weights(), &s, &a, &mut rng).unwrap();
            adam.step(&loss.backward().unwrap()).unwrap();
        }
        p
    }

    fn moments(p: &FlowPolicy, steps: usize, n: usize, seed: u64) -> (f64, f64) {
        let dev = Device::Cpu;
        let sn = Tensor::zeros((n, 1), DType::F32, &dev).unwrap();
        let x0 = normal(&mut seeded(seed), (n, 1), DType::F32, &dev).unwrap();
        let a = vec_f64(&ode_integrate(&p.net().detached(), &sn, &x0, steps).unwrap());
        let mean = a.iter().sum::<f64>() / n as f64;
        let std = (a.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64).sqrt();
        (mean, std)
    }

    /// Mean and std after K Euler steps of the *exact* flow-matching field for N(μ, σ²): the
    /// field is affine in x, v = μ + c(t)(x − tμ) with c = (tσ² − (1 − t))/((1 − t)² + t²σ²).
    fn euler_moments_of_exact_field(mu: f64, sigma: f64, steps: usize) -> (f64, f64) {
        let (h, mut m, mut s) = (1.0 / steps as f64, 0.0, 1.0);
        for k in 0..steps {
            let t = k as f64 * h;
            let c = (t * sigma * sigma - (1.0 - t)) / ((1.0 - t).powi(2) + t * t * sigma * sigma);
            m += h * (mu + c * (m - t * mu));
            s *= 1.0 + h * c;
        }
        (m, s)
    }

    /// Behaviour cloning on a 1-D Gaussian: the trained flow's samples have the target's moments.
    /// With K = 100 steps they match N(μ, σ²) within a few percent. With the spec's K = 10, Euler
    /// itself shrinks the spread (even the exact field gives σ·0.86 here; for σ = 0.2 it would be
    /// σ·0.77), so K = 10 is compared with that exact-field value instead.
    #[test]
    fn bc_flow_matching_learns_a_gaussian() {
        let (mu, sigma) = (0.25, 0.5);
        let p = train_toy(mu, sigma, 256, 800, 3e-3, 42);
        let (m100, s100) = moments(&p, 100, 8192, 7);
        assert!((m100 - mu).abs() < 0.02, "K = 100: mean {m100} vs {mu}");
        assert!(
            (s100 / sigma - 1.0).abs() < 0.04,
            "K = 100: std {s100} vs {sigma}"
        );
        let (m10, s10) = moments(&p, 10, 8192, 7);
        let (em, es) = euler_moments_of_exact_field(mu, sigma, 10);
        assert!((em - mu).abs() < 1e-12 && (es / sigma - 0.86).abs() < 0.01);
        assert!((m10 - mu).abs() < 0.02, "K = 10: mean {m10} vs {mu}");
        assert!(
            (s10 / es - 1.0).abs() < 0.08,
            "K = 10: std {s10} vs exact-field Euler {es}"
        );
        // an untrained flow is far off: the check can fail
        let untrained = train_toy(mu, sigma, 256, 0, 3e-3, 42);
        let (mu0, s0) = moments(&untrained, 100, 2048, 7);
        assert!(
            (mu0 - mu).abs() > 0.05 || (s0 / sigma - 1.0).abs() > 0.2,
            "untrained: {mu0}, {s0}"
        );
    }

    #[test]
    fn actor_implements_the_sim_policy() {
        let mut store = ParamStore::cpu_f32();
        let p = FlowPolicy::new(
            &mut store,
            "pi",
            &FlowConfig {
                hidden: vec![8],
                ..FlowConfig::default()
            },
            &mut seeded(1),
        )
        .unwrap();
        let mut actor = FlowActor::new("flow", p, seeded(2), &Device::Cpu);
        let obs = vec![0.1f32; 3 * OBS_DIM];
        let input = PolicyInput {
            observations: &obs,
            states: &[],
        };
        let mut out = vec![0.0f32; 3 * ACT_DIM];
        actor.act(&input, &mut out).unwrap();
        assert!(out.iter().all(|a| (-1.0..=1.0).contains(a)));
        let mut short = vec![0.0f32; 2];
        assert!(matches!(
            actor.act(&input, &mut short),
            Err(SimError::Policy { .. })
        ));
    }
}
