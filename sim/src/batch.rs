//! The batched environment: N gyroscopes stepped together.
//!
//! # Layout
//! Instances live in blocks of [`LANES`] in struct-of-arrays form (`[f64; LANES]` per field), so the
//! RK4 inner loop runs the same instructions on every lane and the compiler vectorizes it; blocks
//! are independent and large batches step them on a rayon pool.
//!
//! # Determinism
//! Instance `i` of a batch created with seed `s` owns an RNG seeded from `(s, i)` and draws its
//! resets (start state, references, disk speed, randomized parameters) from it alone, so the same
//! `(seed, index)` reproduces the same episodes bit for bit whatever the batch size or the number
//! of threads.
//!
//! # Autoreset
//! An episode is truncated (never terminated) after `episode_steps` control steps. The step that
//! ends it returns the episode's *final* observation with `truncated = 1`. The *next* call to
//! [`BatchEnv::step`] ignores the action sent for that instance, resets it, and returns the first
//! observation of its new episode with `first = 1`, reward 0 and both end flags 0 (the next-step
//! rule of dm_env_rpc, EnvPool and Gymnasium). [`BatchEnv::reset`] resets every instance at once
//! and also reports `first = 1`.

// Lane loops index several arrays in lockstep on purpose: that is the shape the vectorizer needs.
#![allow(clippy::needless_range_loop, clippy::manual_memcpy)]

use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use rand_xoshiro::Xoshiro256PlusPlus;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

use crate::config::{EnvConfig, References};
use crate::dynamics::{accelerations, Torques};
use crate::fastmath::sin_cos;
use crate::params::{
    PhysParams, CONTROL_PERIOD, K_PHI, K_THETA, MAX_DISK_SPEED, MAX_GIMBAL_SPEED, MAX_VOLTAGE,
};
use crate::SimError;

/// Instances per block of the struct-of-arrays layout.
pub const LANES: usize = 8;
/// Observation width.
pub const OBS_DIM: usize = 9;
/// Action width.
pub const ACT_DIM: usize = 2;
/// Recorded samples per control step in [`BatchEnv::step_recorded`] (12.5 ms apart).
pub const SAMPLES_PER_STEP: usize = 4;
/// Largest batch one environment accepts (about 1 GiB of state): bigger requests are errors.
pub const MAX_BATCH: usize = 1 << 22;

type Lanes = [f64; LANES];

/// Wraps an angle to [−π, π).
#[inline(always)]
pub fn wrap_angle(x: f64) -> f64 {
    x - 2.0 * PI * ((x + PI) / (2.0 * PI)).floor()
}

/// The full state of one instance, for model-based controllers, recording and tests.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TrueState {
    pub theta: f64,
    pub theta_dot: f64,
    pub phi: f64,
    pub phi_dot: f64,
    pub theta_ref: f64,
    pub phi_ref: f64,
    /// Disk speed at this instant [rad/s].
    pub omega: f64,
    /// Time since the episode started [s].
    pub t: f64,
}

/// Output buffers of the last `reset` or `step`, dense and row-major.
#[derive(Clone, Debug, Default)]
pub struct StepBuffers {
    /// N × 9 observations.
    pub observations: Vec<f32>,
    /// N rewards (0 on the first step of an episode).
    pub rewards: Vec<f32>,
    /// N flags: the episode reached a terminal state (never, for this task; kept for generality).
    pub terminated: Vec<u8>,
    /// N flags: the episode hit its time limit with this step.
    pub truncated: Vec<u8>,
    /// N flags: this observation starts a new episode (the action sent was ignored).
    pub first: Vec<u8>,
}

impl StepBuffers {
    fn with_len(n: usize) -> StepBuffers {
        StepBuffers {
            observations: vec![0.0; n * OBS_DIM],
            rewards: vec![0.0; n],
            terminated: vec![0; n],
            truncated: vec![0; n],
            first: vec![0; n],
        }
    }
}

#[derive(Clone)]
struct Block {
    theta: Lanes,
    theta_dot: Lanes,
    phi: Lanes,
    phi_dot: Lanes,
    theta_ref: Lanes,
    phi_ref: Lanes,
    omega0: Lanes,
    j1: Lanes,
    j2: Lanes,
    j3: Lanes,
    j_dx3: Lanes,
    f_vr: Lanes,
    f_vb: Lanes,
    f_cr: Lanes,
    f_cb: Lanes,
    /// Control steps taken in the current episode.
    step: [u32; LANES],
    /// The episode ended on the previous step: the next step resets instead of integrating.
    done: [bool; LANES],
    rng: Vec<Xoshiro256PlusPlus>,
    /// Per instance, the actuator noise's own stream (empty without noise): the instance's RNG
    /// jumped 2¹²⁸ draws ahead, so that noise leaves the resets' draws — every trial's initial
    /// condition and parameters — exactly those of the same seed without noise.
    noise_rng: Vec<Xoshiro256PlusPlus>,
    /// Instances in use (the last block of a batch may be partly padding).
    len: usize,
}

fn wide_kernel_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Mixes (seed, index) into the seed of an instance's RNG (SplitMix64 finalizer on each part).
pub fn instance_seed(seed: u64, index: u64) -> u64 {
    fn mix(mut z: u64) -> u64 {
        z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    mix(mix(seed) ^ index.wrapping_mul(0xD6E8_FEB8_6659_FD93))
}

/// Settings shared by every block during one step, hoisted out of the lanes.
struct StepCtx<'a> {
    cfg: &'a EnvConfig,
    h: f64,
    substeps: usize,
    legacy: bool,
    disk_amp: f64,
    disk_w: f64,
    /// Run the integration kernel compiled for AVX2 + FMA (detected at run time).
    wide_kernel: bool,
}

impl Block {
    fn new(
        first_index: usize,
        len: usize,
        seed: u64,
        nominal: &PhysParams,
        actuator_noise: bool,
    ) -> Block {
        let z = [0.0; LANES];
        let mut b = Block {
            theta: z,
            theta_dot: z,
            phi: z,
            phi_dot: z,
            theta_ref: z,
            phi_ref: z,
            omega0: z,
            j1: [nominal.j1; LANES],
            j2: [nominal.j2; LANES],
            j3: [nominal.j3; LANES],
            j_dx3: [nominal.j_dx3; LANES],
            f_vr: [nominal.friction.f_vr; LANES],
            f_vb: [nominal.friction.f_vb; LANES],
            f_cr: [nominal.friction.f_cr; LANES],
            f_cb: [nominal.friction.f_cb; LANES],
            step: [0; LANES],
            done: [true; LANES],
            rng: Vec::with_capacity(len),
            noise_rng: Vec::new(),
            len,
        };
        for l in 0..len {
            let rng =
                Xoshiro256PlusPlus::seed_from_u64(instance_seed(seed, (first_index + l) as u64));
            if actuator_noise {
                let mut noise = rng.clone();
                noise.jump();
                b.noise_rng.push(noise);
            }
            b.rng.push(rng);
        }
        b
    }

    #[inline(always)]
    fn params(&self, l: usize, legacy: bool) -> PhysParams {
        PhysParams {
            j1: self.j1[l],
            j2: self.j2[l],
            j3: self.j3[l],
            j_dx3: self.j_dx3[l],
            friction: crate::params::Friction {
                f_vr: self.f_vr[l],
                f_vb: self.f_vb[l],
                f_cr: self.f_cr[l],
                f_cb: self.f_cb[l],
            },
            legacy_inertia_sign: legacy,
        }
    }

    fn reset_lane(&mut self, l: usize, cfg: &EnvConfig) {
        let r = &cfg.reset;
        let rng = &mut self.rng[l];
        let theta = r.theta.sample(rng);
        let theta_dot = r.theta_dot.sample(rng);
        let phi = r.phi.sample(rng);
        let phi_dot = r.phi_dot.sample(rng);
        let mut theta_ref = r.theta_ref.sample(rng);
        let mut phi_ref = r.phi_ref.sample(rng);
        if r.references_relative {
            theta_ref += theta;
            phi_ref += phi;
        }
        let omega0 = r.omega_rpm.sample(rng) * crate::params::RPM;
        let p = cfg.draw_params(rng);
        self.theta[l] = theta;
        self.theta_dot[l] = theta_dot;
        self.phi[l] = phi;
        self.phi_dot[l] = phi_dot;
        self.theta_ref[l] = theta_ref;
        self.phi_ref[l] = phi_ref;
        self.omega0[l] = omega0;
        self.j1[l] = p.j1;
        self.j2[l] = p.j2;
        self.j3[l] = p.j3;
        self.j_dx3[l] = p.j_dx3;
        self.f_vr[l] = p.friction.f_vr;
        self.f_vb[l] = p.friction.f_vb;
        self.f_cr[l] = p.friction.f_cr;
        self.f_cb[l] = p.friction.f_cb;
        self.step[l] = 0;
        self.done[l] = false;
    }

    #[inline(always)]
    fn omega_at(&self, l: usize, t: f64, ctx: &StepCtx) -> f64 {
        if ctx.disk_amp == 0.0 {
            self.omega0[l]
        } else {
            self.omega0[l] + ctx.disk_amp * sin_cos(ctx.disk_w * t).0
        }
    }

    fn true_state(&self, l: usize, ctx_cfg: &EnvConfig) -> TrueState {
        let t = self.step[l] as f64 * CONTROL_PERIOD;
        let (theta_ref, phi_ref) = references_at(ctx_cfg, self.theta_ref[l], self.phi_ref[l], t);
        let (amp, w) = ctx_cfg.disk_wave();
        TrueState {
            theta: self.theta[l],
            theta_dot: self.theta_dot[l],
            phi: self.phi[l],
            phi_dot: self.phi_dot[l],
            theta_ref,
            phi_ref,
            omega: self.omega0[l] + if amp == 0.0 { 0.0 } else { amp * (w * t).sin() },
            t,
        }
    }

    /// θ̈, φ̈ for all lanes at (θ̇, φ, φ̇) and episode times t.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn accel(
        &self,
        ctx: &StepCtx,
        theta_dot: &Lanes,
        phi: &Lanes,
        phi_dot: &Lanes,
        t: &Lanes,
        tq_theta: &Lanes,
        tq_phi: &Lanes,
        out_theta: &mut Lanes,
        out_phi: &mut Lanes,
    ) {
        for l in 0..LANES {
            let (s, c) = sin_cos(phi[l]);
            let omega = self.omega_at(l, t[l], ctx);
            let p = self.params(l, ctx.legacy);
            let (a, b) = accelerations(
                &p,
                theta_dot[l],
                phi_dot[l],
                s,
                c,
                omega,
                Torques {
                    theta: tq_theta[l],
                    phi: tq_phi[l],
                },
            );
            out_theta[l] = a;
            out_phi[l] = b;
        }
    }

    /// Integrates one control step; `record(sample, block)` sees the state after each quarter.
    #[inline(always)]
    fn integrate(
        &mut self,
        ctx: &StepCtx,
        tq_theta: &Lanes,
        tq_phi: &Lanes,
        mut record: impl FnMut(usize, &Block),
    ) {
        let h = ctx.h;
        let mut t = [0.0; LANES];
        for l in 0..LANES {
            t[l] = self.step[l] as f64 * CONTROL_PERIOD;
        }
        let per_sample = ctx.substeps / SAMPLES_PER_STEP;
        let (mut k1t, mut k1p, mut k2t, mut k2p) =
            ([0.0; LANES], [0.0; LANES], [0.0; LANES], [0.0; LANES]);
        let (mut k3t, mut k3p, mut k4t, mut k4p) =
            ([0.0; LANES], [0.0; LANES], [0.0; LANES], [0.0; LANES]);
        let (mut td2, mut ph2, mut pd2) = ([0.0; LANES], [0.0; LANES], [0.0; LANES]);
        let (mut td3, mut ph3, mut pd3) = ([0.0; LANES], [0.0; LANES], [0.0; LANES]);
        let (mut td4, mut ph4, mut pd4) = ([0.0; LANES], [0.0; LANES], [0.0; LANES]);
        let mut t_mid = [0.0; LANES];
        let mut t_end = [0.0; LANES];
        for sub in 0..ctx.substeps {
            for l in 0..LANES {
                t_mid[l] = t[l] + 0.5 * h;
                t_end[l] = t[l] + h;
            }
            self.accel(
                ctx,
                &self.theta_dot,
                &self.phi,
                &self.phi_dot,
                &t,
                tq_theta,
                tq_phi,
                &mut k1t,
                &mut k1p,
            );
            for l in 0..LANES {
                td2[l] = self.theta_dot[l] + k1t[l] * (0.5 * h);
                ph2[l] = self.phi[l] + self.phi_dot[l] * (0.5 * h);
                pd2[l] = self.phi_dot[l] + k1p[l] * (0.5 * h);
            }
            self.accel(
                ctx, &td2, &ph2, &pd2, &t_mid, tq_theta, tq_phi, &mut k2t, &mut k2p,
            );
            for l in 0..LANES {
                td3[l] = self.theta_dot[l] + k2t[l] * (0.5 * h);
                ph3[l] = self.phi[l] + pd2[l] * (0.5 * h);
                pd3[l] = self.phi_dot[l] + k2p[l] * (0.5 * h);
            }
            self.accel(
                ctx, &td3, &ph3, &pd3, &t_mid, tq_theta, tq_phi, &mut k3t, &mut k3p,
            );
            for l in 0..LANES {
                td4[l] = self.theta_dot[l] + k3t[l] * h;
                ph4[l] = self.phi[l] + pd3[l] * h;
                pd4[l] = self.phi_dot[l] + k3p[l] * h;
            }
            self.accel(
                ctx, &td4, &ph4, &pd4, &t_end, tq_theta, tq_phi, &mut k4t, &mut k4p,
            );
            for l in 0..LANES {
                let w = h / 6.0;
                self.theta[l] += (self.theta_dot[l] + td2[l] * 2.0 + td3[l] * 2.0 + td4[l]) * w;
                self.phi[l] += (self.phi_dot[l] + pd2[l] * 2.0 + pd3[l] * 2.0 + pd4[l]) * w;
                self.theta_dot[l] += (k1t[l] + k2t[l] * 2.0 + k3t[l] * 2.0 + k4t[l]) * w;
                self.phi_dot[l] += (k1p[l] + k2p[l] * 2.0 + k3p[l] * 2.0 + k4p[l]) * w;
                t[l] = t_end[l];
            }
            if per_sample > 0 && (sub + 1) % per_sample == 0 && sub + 1 < ctx.substeps {
                record((sub + 1) / per_sample - 1, self);
            }
        }
    }

    /// Runs [`Self::step`] compiled for the widest vector unit this CPU has. Both builds execute
    /// the same IEEE operations (Rust never fuses a·b + c on its own), so results are bit-identical
    /// whichever runs.
    #[allow(clippy::too_many_arguments)]
    fn step_dispatch(
        &mut self,
        ctx: &StepCtx,
        actions: &[f32],
        obs: &mut [f32],
        rewards: &mut [f32],
        terminated: &mut [u8],
        truncated: &mut [u8],
        first: &mut [u8],
        samples: Option<&mut [TrueState]>,
    ) {
        #[cfg(target_arch = "x86_64")]
        if ctx.wide_kernel {
            // SAFETY: `wide_kernel` is set only after detecting AVX2 and FMA on this CPU.
            unsafe {
                self.step_avx2(
                    ctx, actions, obs, rewards, terminated, truncated, first, samples,
                )
            };
            return;
        }
        self.step(
            ctx, actions, obs, rewards, terminated, truncated, first, samples,
        )
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn step_avx2(
        &mut self,
        ctx: &StepCtx,
        actions: &[f32],
        obs: &mut [f32],
        rewards: &mut [f32],
        terminated: &mut [u8],
        truncated: &mut [u8],
        first: &mut [u8],
        samples: Option<&mut [TrueState]>,
    ) {
        self.step(
            ctx, actions, obs, rewards, terminated, truncated, first, samples,
        )
    }

    /// Steps every lane; writes observations, rewards and flags for the block's instances.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn step(
        &mut self,
        ctx: &StepCtx,
        actions: &[f32],
        obs: &mut [f32],
        rewards: &mut [f32],
        terminated: &mut [u8],
        truncated: &mut [u8],
        first: &mut [u8],
        mut samples: Option<&mut [TrueState]>,
    ) {
        let cfg = ctx.cfg;
        let mut tq_theta = [0.0; LANES];
        let mut tq_phi = [0.0; LANES];
        let mut applied = [[0.0f64; 2]; LANES];
        for l in 0..self.len {
            let at = cfg.applied_action(actions[2 * l] as f64);
            let ap = cfg.applied_action(actions[2 * l + 1] as f64);
            applied[l] = [at, ap];
            let [vt, vp] = if cfg.actuator_noise > 0.0 {
                let rng = &mut self.noise_rng[l];
                let zt: f64 = rng.sample(StandardNormal);
                let zp: f64 = rng.sample(StandardNormal);
                [
                    cfg.applied_action(at + cfg.actuator_noise * zt),
                    cfg.applied_action(ap + cfg.actuator_noise * zp),
                ]
            } else {
                [at, ap]
            };
            tq_theta[l] = K_THETA * MAX_VOLTAGE * vt;
            tq_phi[l] = K_PHI * MAX_VOLTAGE * vp;
        }
        let len = self.len;
        match samples.as_deref_mut() {
            None => self.integrate(ctx, &tq_theta, &tq_phi, |_, _| {}),
            Some(buf) => {
                let ctx_cfg = cfg;
                self.integrate(ctx, &tq_theta, &tq_phi, |sample, b| {
                    for l in 0..len {
                        let mut s = b.true_state(l, ctx_cfg);
                        s.t += (sample + 1) as f64 * CONTROL_PERIOD / SAMPLES_PER_STEP as f64;
                        let (tr, pr) = references_at(ctx_cfg, b.theta_ref[l], b.phi_ref[l], s.t);
                        s.theta_ref = tr;
                        s.phi_ref = pr;
                        let (amp, w) = ctx_cfg.disk_wave();
                        s.omega = b.omega0[l]
                            + if amp == 0.0 {
                                0.0
                            } else {
                                amp * (w * s.t).sin()
                            };
                        buf[l * SAMPLES_PER_STEP + sample] = s;
                    }
                })
            }
        }
        if cfg.clip_velocities {
            for l in 0..LANES {
                self.theta_dot[l] = self.theta_dot[l].clamp(-MAX_GIMBAL_SPEED, MAX_GIMBAL_SPEED);
                self.phi_dot[l] = self.phi_dot[l].clamp(-MAX_GIMBAL_SPEED, MAX_GIMBAL_SPEED);
            }
        }
        // Observation trigonometry for every lane at once (vectorizes); reset lanes redo theirs.
        let (mut sin_t, mut cos_t, mut sin_p, mut cos_p) =
            ([0.0; LANES], [0.0; LANES], [0.0; LANES], [0.0; LANES]);
        for l in 0..LANES {
            (sin_t[l], cos_t[l]) = sin_cos(self.theta[l]);
            (sin_p[l], cos_p[l]) = sin_cos(self.phi[l]);
        }
        for l in 0..len {
            terminated[l] = 0;
            let s = if self.done[l] {
                self.reset_lane(l, cfg);
                (sin_t[l], cos_t[l]) = sin_cos(self.theta[l]);
                (sin_p[l], cos_p[l]) = sin_cos(self.phi[l]);
                rewards[l] = 0.0;
                truncated[l] = 0;
                first[l] = 1;
                self.true_state(l, cfg)
            } else {
                self.step[l] += 1;
                let s = self.true_state(l, cfg);
                let last = self.step[l] >= cfg.episode_steps;
                let r = cfg.reward.reward(
                    wrap_angle(s.theta - s.theta_ref),
                    wrap_angle(s.phi - s.phi_ref),
                    s.theta_dot,
                    s.phi_dot,
                    applied[l][0],
                    applied[l][1],
                    last,
                );
                rewards[l] = r as f32;
                truncated[l] = last as u8;
                first[l] = 0;
                self.done[l] = last;
                s
            };
            write_obs(
                &s,
                [sin_t[l], cos_t[l], sin_p[l], cos_p[l]],
                &mut obs[l * OBS_DIM..(l + 1) * OBS_DIM],
            );
            if let Some(buf) = samples.as_deref_mut() {
                // After a reset the whole step's samples are the new start state.
                if first[l] == 1 {
                    buf[l * SAMPLES_PER_STEP..(l + 1) * SAMPLES_PER_STEP].fill(s);
                } else {
                    buf[l * SAMPLES_PER_STEP + SAMPLES_PER_STEP - 1] = s;
                }
            }
        }
    }

    fn reset_all(&mut self, cfg: &EnvConfig, obs: &mut [f32]) {
        for l in 0..self.len {
            self.reset_lane(l, cfg);
            let s = self.true_state(l, cfg);
            let (st, ct) = sin_cos(s.theta);
            let (sp, cp) = sin_cos(s.phi);
            write_obs(
                &s,
                [st, ct, sp, cp],
                &mut obs[l * OBS_DIM..(l + 1) * OBS_DIM],
            );
        }
    }
}

/// The 9-D observation of a state, given (sin θ, cos θ, sin φ, cos φ).
#[inline(always)]
fn write_obs(s: &TrueState, [st, ct, sp, cp]: [f64; 4], out: &mut [f32]) {
    out[0] = ct as f32;
    out[1] = st as f32;
    out[2] = (s.theta_dot / MAX_GIMBAL_SPEED) as f32;
    out[3] = cp as f32;
    out[4] = sp as f32;
    out[5] = (s.phi_dot / MAX_GIMBAL_SPEED) as f32;
    out[6] = (s.theta_ref / PI) as f32;
    out[7] = (s.phi_ref / PI) as f32;
    out[8] = (s.omega / MAX_DISK_SPEED) as f32;
}

/// References at episode time t for an instance whose drawn (random-mode) references are given.
#[inline]
fn references_at(cfg: &EnvConfig, theta_ref: f64, phi_ref: f64, t: f64) -> (f64, f64) {
    match &cfg.references {
        References::Random => (theta_ref, phi_ref),
        References::Schedule { theta, phi } => (theta.at(t), phi.at(t)),
    }
}

/// N gyroscope instances with shared configuration, stepped together.
pub struct BatchEnv {
    config: EnvConfig,
    seed: u64,
    len: usize,
    blocks: Vec<Block>,
    pool: Option<rayon::ThreadPool>,
    /// Step on the calling thread (threads = 1).
    single_thread: bool,
    /// Use the AVX2 build of the integration kernel.
    wide_kernel: bool,
    out: StepBuffers,
    samples: Vec<TrueState>,
}

/// One block with its slices of the actions and output buffers.
type BlockJob<'a> = (
    (
        (
            (((&'a mut Block, &'a [f32]), &'a mut [f32]), &'a mut [f32]),
            &'a mut [u8],
        ),
        &'a mut [u8],
    ),
    &'a mut [u8],
);

/// Blocks per parallel task: large enough that scheduling is noise next to the work.
const BLOCKS_PER_TASK: usize = 32;

impl BatchEnv {
    /// `threads`: 1 steps on the calling thread, k > 1 on a dedicated pool of k threads, 0 on
    /// rayon's global pool.
    pub fn new(
        config: EnvConfig,
        len: usize,
        seed: u64,
        threads: usize,
    ) -> Result<BatchEnv, SimError> {
        config.validate()?;
        if len == 0 || len > MAX_BATCH {
            return Err(SimError::InvalidBatchSize {
                requested: len,
                max: MAX_BATCH,
            });
        }
        if threads > 1024 {
            return Err(SimError::InvalidConfig(format!(
                "threads must be ≤ 1024, got {threads}"
            )));
        }
        let nominal = config.nominal_params();
        let blocks = (0..len.div_ceil(LANES))
            .map(|b| {
                Block::new(
                    b * LANES,
                    (len - b * LANES).min(LANES),
                    seed,
                    &nominal,
                    config.actuator_noise > 0.0,
                )
            })
            .collect();
        let pool = if threads > 1 {
            Some(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .map_err(|e| {
                        SimError::InvalidConfig(format!("cannot start {threads} threads: {e}"))
                    })?,
            )
        } else {
            None
        };
        Ok(BatchEnv {
            config,
            seed,
            len,
            blocks,
            pool,
            single_thread: threads == 1,
            wide_kernel: wide_kernel_available(),
            out: StepBuffers::with_len(len),
            samples: Vec::new(),
        })
    }

    /// Use the portable kernel even where AVX2 is available (to check they agree bit for bit).
    #[doc(hidden)]
    pub fn use_portable_kernel(&mut self) {
        self.wide_kernel = false;
    }

    pub fn config(&self) -> &EnvConfig {
        &self.config
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The buffers of the last reset or step.
    pub fn buffers(&self) -> &StepBuffers {
        &self.out
    }

    /// Starts a new episode in every instance.
    pub fn reset(&mut self) -> &StepBuffers {
        let cfg = &self.config;
        let out = &mut self.out;
        for (b, obs) in self
            .blocks
            .iter_mut()
            .zip(out.observations.chunks_mut(LANES * OBS_DIM))
        {
            b.reset_all(cfg, obs);
        }
        out.rewards.fill(0.0);
        out.terminated.fill(0);
        out.truncated.fill(0);
        out.first.fill(1);
        &self.out
    }

    fn check_actions(&self, actions: &[f32]) -> Result<(), SimError> {
        if actions.len() != self.len * ACT_DIM {
            return Err(SimError::ActionShape {
                expected: self.len * ACT_DIM,
                got: actions.len(),
            });
        }
        if let Some(i) = actions.iter().position(|a| !a.is_finite()) {
            return Err(SimError::NonFiniteAction {
                instance: i / ACT_DIM,
                component: i % ACT_DIM,
                value: actions[i],
            });
        }
        Ok(())
    }

    /// One control step of every instance with actions N × 2 (normalized voltages). Invalid
    /// actions are rejected before anything changes.
    pub fn step(&mut self, actions: &[f32]) -> Result<&StepBuffers, SimError> {
        self.check_actions(actions)?;
        self.run_step(actions, false);
        Ok(&self.out)
    }

    /// Like [`step`](Self::step), and also records each instance's state at the 4 sample instants
    /// of the step (12.5 ms apart, the last one after velocity clipping): N × 4 states, instance-major.
    /// Needs a substep count divisible by 4.
    pub fn step_recorded(
        &mut self,
        actions: &[f32],
    ) -> Result<(&StepBuffers, &[TrueState]), SimError> {
        if !(self.config.substeps as usize).is_multiple_of(SAMPLES_PER_STEP) {
            return Err(SimError::InvalidConfig(format!(
                "recording needs substeps divisible by {SAMPLES_PER_STEP}, got {}",
                self.config.substeps
            )));
        }
        self.check_actions(actions)?;
        self.samples
            .resize(self.len * SAMPLES_PER_STEP, TrueState::default());
        self.run_step(actions, true);
        Ok((&self.out, &self.samples))
    }

    fn run_step(&mut self, actions: &[f32], record: bool) {
        let (disk_amp, disk_w) = self.config.disk_wave();
        let ctx = StepCtx {
            cfg: &self.config,
            h: CONTROL_PERIOD / self.config.substeps as f64,
            substeps: self.config.substeps as usize,
            legacy: self.config.legacy_inertia_sign,
            disk_amp,
            disk_w,
            wide_kernel: self.wide_kernel,
        };
        let out = &mut self.out;
        let sample_chunk = if record { LANES * SAMPLES_PER_STEP } else { 1 };
        let samples: &mut [TrueState] = if record { &mut self.samples } else { &mut [] };
        let work = |item: BlockJob<'_>, s: Option<&mut [TrueState]>| {
            let ((((((b, a), o), r), te), tr), f) = item;
            b.step_dispatch(&ctx, a, o, r, te, tr, f, s);
        };
        if self.single_thread || self.blocks.len() < 2 {
            let mut sample_iter = samples.chunks_mut(sample_chunk);
            for item in self
                .blocks
                .iter_mut()
                .zip(actions.chunks(LANES * ACT_DIM))
                .zip(out.observations.chunks_mut(LANES * OBS_DIM))
                .zip(out.rewards.chunks_mut(LANES))
                .zip(out.terminated.chunks_mut(LANES))
                .zip(out.truncated.chunks_mut(LANES))
                .zip(out.first.chunks_mut(LANES))
            {
                let s = if record { sample_iter.next() } else { None };
                work(item, s);
            }
            return;
        }
        let mut run = || {
            let iter = self
                .blocks
                .par_iter_mut()
                .zip(actions.par_chunks(LANES * ACT_DIM))
                .zip(out.observations.par_chunks_mut(LANES * OBS_DIM))
                .zip(out.rewards.par_chunks_mut(LANES))
                .zip(out.terminated.par_chunks_mut(LANES))
                .zip(out.truncated.par_chunks_mut(LANES))
                .zip(out.first.par_chunks_mut(LANES))
                .with_min_len(BLOCKS_PER_TASK);
            if record {
                iter.zip(samples.par_chunks_mut(sample_chunk))
                    .for_each(|(item, s)| work(item, Some(s)));
            } else {
                iter.for_each(|item| work(item, None));
            }
        };
        match &self.pool {
            Some(pool) => pool.install(run),
            None => run(),
        }
    }

    /// Bytes this environment holds: instance blocks, their RNGs and the output buffers.
    pub fn memory_bytes(&self) -> usize {
        let blocks = self.blocks.capacity() * std::mem::size_of::<Block>()
            + self
                .blocks
                .iter()
                .map(|b| {
                    (b.rng.capacity() + b.noise_rng.capacity())
                        * std::mem::size_of::<Xoshiro256PlusPlus>()
                })
                .sum::<usize>();
        let out = &self.out;
        let buffers = (out.observations.capacity() + out.rewards.capacity()) * 4
            + out.terminated.capacity()
            + out.truncated.capacity()
            + out.first.capacity()
            + self.samples.capacity() * std::mem::size_of::<TrueState>();
        blocks + buffers
    }

    /// True states of all instances (for model-based controllers such as FL).
    pub fn true_states(&self, out: &mut Vec<TrueState>) {
        out.clear();
        for b in &self.blocks {
            for l in 0..b.len {
                out.push(b.true_state(l, &self.config));
            }
        }
    }

    /// The physical parameters instance `i` is simulating in its current episode.
    pub fn instance_params(&self, i: usize) -> Option<PhysParams> {
        let b = self.blocks.get(i / LANES)?;
        (i % LANES < b.len).then(|| b.params(i % LANES, self.config.legacy_inertia_sign))
    }

    /// Control steps taken in each instance's current episode.
    pub fn episode_step(&self, i: usize) -> Option<u32> {
        let b = self.blocks.get(i / LANES)?;
        (i % LANES < b.len).then(|| b.step[i % LANES])
    }
}
