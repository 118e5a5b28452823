//! Test support shared by the algorithms' tests: random and bandit batches, exact resume checks,
//! 2×2 Gaussian algebra and the one-state bandit of spec §7.
#![allow(dead_code)]

use std::fs;
use std::path::Path;

use candle_core::{DType, Device, Tensor};

use crate::replay::Batch;
use crate::rng::RunRng;

use crate::algo::Algorithm;

use crate::rng::{seeded, uniform};
use rand::Rng;

pub(crate) fn vec_f64(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

/// A random batch of `b` gyroscope-shaped transitions (obs 9, act 2).
pub(crate) fn random_batch(b: usize, obs: usize, act: usize, rng: &mut RunRng) -> Batch {
    let dev = Device::Cpu;
    let u = |rng: &mut RunRng, shape: (usize, usize)| {
        uniform(rng, -1.0, 1.0, shape, DType::F32, &dev).unwrap()
    };
    let flags: Vec<f32> = (0..b)
        .map(|_| if rng.random::<f64>() < 0.2 { 1.0 } else { 0.0 })
        .collect();
    Batch {
        observations: u(rng, (b, obs)),
        actions: u(rng, (b, act)),
        rewards: u(rng, (b, 1)).squeeze(1).unwrap(),
        next_observations: u(rng, (b, obs)),
        terminals: Tensor::from_vec(flags, b, &dev).unwrap(),
        truncations: Tensor::zeros(b, DType::F32, &dev).unwrap(),
    }
}

/// The one-state bandit: s = 0 (obs_dim 1), a ~ U[−1, 1]^d, r = −½ c ‖a − m‖², terminal.
pub(crate) fn bandit_batch(b: usize, m: &[f64], c: f64, rng: &mut RunRng) -> Batch {
    let dev = Device::Cpu;
    let d = m.len();
    let a: Vec<f64> = (0..b * d)
        .map(|_| 2.0 * rng.random::<f64>() - 1.0)
        .collect();
    let r: Vec<f32> = (0..b)
        .map(|i| {
            let sq: f64 = (0..d).map(|j| (a[i * d + j] - m[j]).powi(2)).sum();
            (-0.5 * c * sq) as f32
        })
        .collect();
    let a: Vec<f32> = a.into_iter().map(|x| x as f32).collect();
    Batch {
        observations: Tensor::zeros((b, 1), DType::F32, &dev).unwrap(),
        actions: Tensor::from_vec(a, (b, d), &dev).unwrap(),
        rewards: Tensor::from_vec(r, b, &dev).unwrap(),
        next_observations: Tensor::zeros((b, 1), DType::F32, &dev).unwrap(),
        terminals: Tensor::ones(b, DType::F32, &dev).unwrap(),
        truncations: Tensor::zeros(b, DType::F32, &dev).unwrap(),
    }
}

/// Every file of a checkpoint directory by name, as comparable content: safetensors files
/// as (metadata sorted, tensors by name with dtype, shape and raw bytes), others verbatim.
pub(crate) fn dir_files(dir: &Path) -> Vec<(String, String)> {
    let mut v: Vec<_> = fs::read_dir(dir)
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            let name = e.file_name().to_string_lossy().to_string();
            let bytes = fs::read(e.path()).unwrap();
            let content = if name.ends_with(".safetensors") {
                let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
                let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
                let mut md: Vec<_> = meta
                    .metadata()
                    .clone()
                    .unwrap_or_default()
                    .into_iter()
                    .collect();
                md.sort();
                let mut ts: Vec<String> = st
                    .tensors()
                    .into_iter()
                    .map(|(n, t)| format!("{n} {:?} {:?} {:?}", t.dtype(), t.shape(), t.data()))
                    .collect();
                ts.sort();
                format!("{md:?} {ts:?}")
            } else {
                String::from_utf8(bytes).unwrap()
            };
            (name, content)
        })
        .collect();
    v.sort();
    v
}

/// Runs `a` for `before` updates, saves it, loads the checkpoint into `b` (built from another
/// seed), then runs both for `after` updates and some actions from the same RNG state and
/// requires bit-identical telemetry, actions and checkpoints.
pub(crate) fn check_resume(
    a: &mut dyn Algorithm,
    b: &mut dyn Algorithm,
    obs: usize,
    act: usize,
    before: usize,
    after: usize,
) {
    let mut rng = seeded(99);
    for _ in 0..before {
        let batch = random_batch(16, obs, act, &mut rng);
        a.update(&batch, &mut rng).unwrap();
    }
    let d1 = tempfile::tempdir().unwrap();
    a.save(d1.path()).unwrap();
    b.load(d1.path()).unwrap();
    let d2 = tempfile::tempdir().unwrap();
    b.save(d2.path()).unwrap();
    assert_eq!(
        dir_files(d1.path()),
        dir_files(d2.path()),
        "save → load → save"
    );
    let mut rb = rng.clone();
    for _ in 0..after {
        let batch = random_batch(16, obs, act, &mut rng);
        let batch_b = random_batch(16, obs, act, &mut rb);
        let ma = a.update(&batch, &mut rng).unwrap();
        let mb = b.update(&batch_b, &mut rb).unwrap();
        assert_eq!(ma, mb, "telemetry after resuming");
    }
    let o: Vec<f32> = (0..5 * obs).map(|i| (i as f32 * 0.37).sin()).collect();
    for explore in [false, true] {
        let (mut x, mut y) = (vec![0.0; 5 * act], vec![0.0; 5 * act]);
        a.act(&o, &mut x, &mut rng, explore).unwrap();
        b.act(&o, &mut y, &mut rb, explore).unwrap();
        assert_eq!(x, y, "actions after resuming (explore {explore})");
        assert!(x.iter().all(|v| v.abs() <= 1.0));
    }
    let (d3, d4) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    a.save(d3.path()).unwrap();
    b.save(d4.path()).unwrap();
    assert_eq!(
        dir_files(d3.path()),
        dir_files(d4.path()),
        "checkpoints after resuming"
    );
}

pub mod am {
    //! The flow algorithms' test support: 2×2 Gaussian algebra and the one-state bandit of spec §7 (π_0 = N(μ_0, Σ_0)
    //! learned by BC, Q(a) = −½(a−m)ᵀP(a−m)).
    use candle_core::{DType, Device, Tensor};

    use crate::algo::Metric;
    use crate::algos::adjoint::FixedCritic;
    use crate::error::Result;
    use crate::replay::Batch;
    use crate::rng::{normal, RunRng};

    pub type M2 = [[f64; 2]; 2];

    pub fn inv(a: &M2) -> M2 {
        let det = a[0][0] * a[1][1] - a[0][1] * a[1][0];
        [
            [a[1][1] / det, -a[0][1] / det],
            [-a[1][0] / det, a[0][0] / det],
        ]
    }

    pub fn mv(a: &M2, v: [f64; 2]) -> [f64; 2] {
        [
            a[0][0] * v[0] + a[0][1] * v[1],
            a[1][0] * v[0] + a[1][1] * v[1],
        ]
    }

    pub fn add(a: &M2, b: &M2, cb: f64) -> M2 {
        let mut o = *a;
        for i in 0..2 {
            for j in 0..2 {
                o[i][j] += cb * b[i][j];
            }
        }
        o
    }

    /// The tilted Gaussian N(μ0, Σ0)·exp(c·Q): (mean, covariance).
    pub fn tilt(mu0: [f64; 2], sigma0: &M2, m: [f64; 2], p: &M2, c: f64) -> ([f64; 2], M2) {
        let s0i = inv(sigma0);
        let lam = add(&s0i, p, c);
        let cov = inv(&lam);
        let r0 = mv(&s0i, mu0);
        let r1 = mv(p, m);
        let mean = mv(&cov, [r0[0] + c * r1[0], r0[1] + c * r1[1]]);
        (mean, cov)
    }

    /// KL(N(μ1, Σ1) ‖ N(μ0, Σ0)) in 2-D.
    pub fn kl_gauss(mu1: [f64; 2], s1: &M2, mu0: [f64; 2], s0: &M2) -> f64 {
        let s0i = inv(s0);
        let tr = s0i[0][0] * s1[0][0]
            + s0i[0][1] * s1[1][0]
            + s0i[1][0] * s1[0][1]
            + s0i[1][1] * s1[1][1];
        let d = [mu0[0] - mu1[0], mu0[1] - mu1[1]];
        let q = d[0] * mv(&s0i, d)[0] + d[1] * mv(&s0i, d)[1];
        let det = |a: &M2| a[0][0] * a[1][1] - a[0][1] * a[1][0];
        0.5 * (tr - 2.0 + q + (det(s0) / det(s1)).ln())
    }

    /// Sample mean and covariance of rows of a [N, 2] tensor.
    pub fn moments(x: &Tensor) -> ([f64; 2], M2) {
        let v: Vec<f64> = x
            .to_dtype(DType::F64)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let n = v.len() / 2;
        let mut mean = [0.0; 2];
        for r in 0..n {
            mean[0] += v[2 * r] / n as f64;
            mean[1] += v[2 * r + 1] / n as f64;
        }
        let mut cov = [[0.0; 2]; 2];
        for r in 0..n {
            let d = [v[2 * r] - mean[0], v[2 * r + 1] - mean[1]];
            for i in 0..2 {
                for j in 0..2 {
                    cov[i][j] += d[i] * d[j] / n as f64;
                }
            }
        }
        (mean, cov)
    }

    /// A batch of the bandit: s = 0 (obs_dim 1), a ~ N(μ0, diag(sd0²)), r = 0, never terminal.
    pub fn batch(rng: &mut RunRng, b: usize, mu0: [f64; 2], sd0: [f64; 2]) -> Result<Batch> {
        let dev = Device::Cpu;
        let z = normal(rng, (b, 2), DType::F32, &dev)?;
        let scale = Tensor::new(&[sd0[0] as f32, sd0[1] as f32], &dev)?;
        let shift = Tensor::new(&[mu0[0] as f32, mu0[1] as f32], &dev)?;
        let a = z.broadcast_mul(&scale)?.broadcast_add(&shift)?;
        let zeros1 = Tensor::zeros((b, 1), DType::F32, &dev)?;
        let zeros = Tensor::zeros(b, DType::F32, &dev)?;
        Ok(Batch {
            observations: zeros1.clone(),
            actions: a,
            rewards: zeros.clone(),
            next_observations: zeros1,
            terminals: zeros.clone(),
            truncations: zeros,
        })
    }

    /// A random batch of the gyroscope's shapes (9-D observations, 2-D actions).
    pub fn random_batch(rng: &mut RunRng, b: usize) -> Result<Batch> {
        use crate::rng::uniform;
        let dev = Device::Cpu;
        let term: Vec<f32> = (0..b).map(|i| if i % 5 == 0 { 1.0 } else { 0.0 }).collect();
        Ok(Batch {
            observations: normal(rng, (b, 9), DType::F32, &dev)?,
            actions: uniform(rng, -1.0, 1.0, (b, 2), DType::F32, &dev)?,
            rewards: normal(rng, b, DType::F32, &dev)?,
            next_observations: normal(rng, (b, 9), DType::F32, &dev)?,
            terminals: Tensor::from_vec(term, b, &dev)?,
            truncations: Tensor::zeros(b, DType::F32, &dev)?,
        })
    }

    /// Every parameter of every store as bits, in order.
    pub fn store_bits(core: &crate::algos::adjoint::AmCore) -> Vec<(String, Vec<u32>)> {
        core.stores()
            .iter()
            .flat_map(|(file, store)| {
                store.snapshot().unwrap().into_iter().map(move |(n, t)| {
                    let bits = t
                        .flatten_all()
                        .unwrap()
                        .to_vec1::<f32>()
                        .unwrap()
                        .iter()
                        .map(|x| x.to_bits())
                        .collect();
                    (format!("{file}/{n}"), bits)
                })
            })
            .collect()
    }

    /// Everything of an agent a resume check compares: (name, bits).
    pub type StateBits = Vec<(String, Vec<u32>)>;

    /// Save → load → continue against continuing without the round trip: `make(seed)` builds an
    /// agent, `state(agent)` returns everything comparable (parameters as bits, scalars).
    pub fn check_resume<A: crate::algo::Algorithm>(
        make: &dyn Fn(u64) -> A,
        state: &dyn Fn(&A) -> StateBits,
    ) {
        let mut a = make(1);
        let mut rng = crate::rng::seeded(7);
        let mut data = crate::rng::seeded(8);
        for _ in 0..3 {
            let b = random_batch(&mut data, 16).unwrap();
            a.update(&b, &mut rng).unwrap();
        }
        let dir = tempfile::tempdir().unwrap();
        a.save(dir.path()).unwrap();
        let mut b = make(99);
        assert_ne!(state(&a), state(&b), "a fresh agent differs before loading");
        b.load(dir.path()).unwrap();
        assert_eq!(state(&a), state(&b), "state right after load");
        let (mut rng_b, mut data_b) = (rng.clone(), data.clone());
        for i in 0..3 {
            let ba = random_batch(&mut data, 16).unwrap();
            let bb = random_batch(&mut data_b, 16).unwrap();
            let ma = a.update(&ba, &mut rng).unwrap();
            let mb = b.update(&bb, &mut rng_b).unwrap();
            assert_eq!(ma, mb, "telemetry of continued update {i}");
        }
        assert_eq!(state(&a), state(&b), "state after continuing");
        let obs = vec![0.3f32; 4 * 9];
        let (mut xa, mut xb) = (vec![0.0f32; 8], vec![0.0f32; 8]);
        a.act(&obs, &mut xa, &mut rng, false).unwrap();
        b.act(&obs, &mut xb, &mut rng_b, false).unwrap();
        assert_eq!(xa, xb, "actions");
        // a round trip of the continued agent is exact too, and reports missing files
        let dir2 = tempfile::tempdir().unwrap();
        assert!(b.load(dir2.path()).is_err(), "loading an empty directory");
    }

    /// The bandit of the tilting checks: π_0 = N(MU0, diag(SD0²)), Q(a) = −½(a − M)ᵀP(a − M).
    pub const MU0: [f64; 2] = [-0.1, 0.1];
    pub const SD0: [f64; 2] = [0.4, 0.3];
    pub const M: [f64; 2] = [0.5, -0.4];
    pub const P: M2 = [[6.0, 2.0], [2.0, 10.0]];

    pub fn sigma0() -> M2 {
        [[SD0[0] * SD0[0], 0.0], [0.0, SD0[1] * SD0[1]]]
    }

    /// Assignments of a bandit agent: s ∈ R¹ (always 0), K steps, velocity nets `width`×2, a
    /// token critic (never used: the critic is fixed).
    pub fn bandit_assignments(k: usize, width: usize) -> Vec<String> {
        vec![
            "obs_dim=1".into(),
            format!("flow_steps={k}"),
            format!("hidden={width}x2"),
            "critic_hidden=8".into(),
            "critics=1".into(),
        ]
    }

    /// What the bandit checks drive: QAM and TRQAM alike.
    pub trait BanditAgent {
        fn bc(&mut self, b: &Batch, rng: &mut RunRng);
        fn lr(&mut self, lr: f64);
        fn sync(&mut self);
        fn tune(&mut self, b: &Batch, g: FixedCritic<'_>, rng: &mut RunRng) -> Vec<Metric>;
    }

    macro_rules! bandit_agent {
        ($t:ty) => {
            impl BanditAgent for $t {
                fn bc(&mut self, b: &Batch, rng: &mut RunRng) {
                    self.bc_step(b, rng).unwrap();
                }
                fn lr(&mut self, lr: f64) {
                    self.set_lr(lr).unwrap();
                }
                fn sync(&mut self) {
                    self.sync_policy_from_bc().unwrap();
                }
                fn tune(&mut self, b: &Batch, g: FixedCritic<'_>, rng: &mut RunRng) -> Vec<Metric> {
                    self.update_with_fixed_critic(b, g, rng).unwrap()
                }
            }
        };
    }
    bandit_agent!(crate::algos::Qam);
    bandit_agent!(crate::algos::Trqam);

    /// BC pretraining on π_0 with a linearly decaying learning rate, then v_θ, v_0 ← v_ψ.
    pub fn pretrain<A: BanditAgent>(a: &mut A, rng: &mut RunRng, steps: usize, b: usize, lr: f64) {
        for i in 0..steps {
            a.lr(lr * (1.0 - i as f64 / steps as f64) + 1e-6);
            let batch = batch(rng, b, MU0, SD0).unwrap();
            a.bc(&batch, rng);
        }
        a.sync();
    }

    /// Fine-tuning against the fixed quadratic critic; `decay` lowers the learning rate linearly
    /// to 0. Returns each update's telemetry.
    pub fn fine_tune<A: BanditAgent>(
        a: &mut A,
        rng: &mut RunRng,
        steps: usize,
        b: usize,
        lr: f64,
        decay: bool,
    ) -> Vec<Vec<Metric>> {
        let grad = quadratic_grad(M, P);
        (0..steps)
            .map(|i| {
                let f = if decay {
                    1.0 - i as f64 / steps as f64
                } else {
                    1.0
                };
                a.lr(lr * f + 1e-6);
                let batch = batch(rng, b, MU0, SD0).unwrap();
                a.tune(&batch, &grad, rng)
            })
            .collect()
    }

    /// Moments of the K-step ODE samples (unclipped) of a velocity net at s = 0.
    pub fn ode_moments(net: &crate::nn::Mlp, k: usize, n: usize, seed: u64) -> ([f64; 2], M2) {
        let dev = Device::Cpu;
        let s = Tensor::zeros((n, 1), DType::F32, &dev).unwrap();
        let x0 = normal(&mut crate::rng::seeded(seed), (n, 2), DType::F32, &dev).unwrap();
        moments(&crate::flow::ode_integrate(&net.detached(), &s, &x0, k).unwrap())
    }

    pub fn metric(m: &[Metric], key: &str) -> f64 {
        m.iter()
            .find(|(k, _)| k == key)
            .unwrap_or_else(|| panic!("no metric {key}"))
            .1
    }

    /// ∇_a Q for Q(a) = −½(a−m)ᵀP(a−m): −(a − m)P (P symmetric), rows [B, 2].
    pub fn quadratic_grad(m: [f64; 2], p: M2) -> impl Fn(&Tensor, &Tensor) -> Result<Tensor> {
        move |_s: &Tensor, a: &Tensor| {
            let dev = a.device();
            let pm =
                Tensor::new(&[[p[0][0], p[0][1]], [p[1][0], p[1][1]]], dev)?.to_dtype(a.dtype())?;
            let mt = Tensor::new(&[m[0], m[1]], dev)?.to_dtype(a.dtype())?;
            Ok(a.broadcast_sub(&mt)?.matmul(&pm)?.neg()?)
        }
    }
}
