//! The training loop every algorithm shares: offline phase on a dataset, online phase with N
//! parallel environments, periodic evaluation with the simulator's protocol, metric events and
//! exact checkpoints.
//!
//! Step counter: the loop counts *updates* (`step` of every metric event); online, each batched
//! environment step adds N environment steps (`perf/env_steps`). Evaluation runs on its own
//! seeded instances (the protocol's default seed), never on the training environments.
//!
//! Between updates (and environment steps) the loop lends the algorithm and the replay buffer to
//! an optional [`ActorHub`], which answers remote actors' action requests and adds the
//! transitions they push; with [`ActorMode::Remote`] those transitions are the online phase's
//! only experience (see [`crate::actors`]).
//!
//! Checkpoints (with a checkpoint directory): `step-N/` every `checkpoint_every` updates and at
//! the end, exact (algorithm, replay, loop state), for resuming; and `best/`, the policy of the
//! best evaluation so far (see [`BestRecord::beats`] for the rule), the algorithm's files only,
//! with `best.json` ([`BestRecord`]), for serving. Writing `best/` reads the algorithm and
//! nothing else, so it changes no training number.

use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::Device;
use gyro_sim::eval::{evaluate, EvalOptions, EvalReport, DEFAULT_EVAL_SEED};
use gyro_sim::{EnvConfig, ACT_DIM};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::actors::{ActorHub, ActorMode, REMOTE_POLL};
use crate::algo::{AlgoPolicy, Algorithm, Metric};
use crate::dataset::Dataset;
use crate::env::EnvSource;
use crate::error::{ensure, invalid, LearnerError, Result};
use crate::replay::ReplayBuffer;
use crate::rng::{seeded, RunRng};

/// What the loop does, in updates and environment steps.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Behaviour-cloning pretraining updates on the dataset before offline training (algorithms
    /// without a pretraining phase skip it).
    #[serde(default)]
    pub pretrain_steps: u64,
    /// Updates on the dataset alone.
    pub offline_steps: u64,
    /// Batched environment steps online (each adds `num_envs` transitions).
    pub online_steps: u64,
    pub batch_size: usize,
    pub num_envs: usize,
    /// Online: batched steps with uniform random actions before the policy acts (when no
    /// offline phase preceded).
    pub warmup_steps: u64,
    /// Updates after each batched environment step.
    pub updates_per_step: usize,
    pub replay_capacity: usize,
    /// Updates between evaluations (0: only the final one).
    pub eval_every: u64,
    pub eval_trials: usize,
    pub final_eval_trials: usize,
    /// Updates between checkpoints (0: only the final one).
    pub checkpoint_every: u64,
    /// Updates between aggregated training-metric events.
    pub log_every: u64,
    pub seed: u64,
    pub env: EnvConfig,
    /// Where online experience comes from: the run's own environments or remote actors.
    #[serde(default)]
    pub actors: ActorMode,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            pretrain_steps: 0,
            offline_steps: 10_000,
            online_steps: 0,
            batch_size: 256,
            num_envs: 8,
            warmup_steps: 200,
            updates_per_step: 1,
            replay_capacity: 1_000_000,
            eval_every: 2_000,
            eval_trials: 50,
            final_eval_trials: 200,
            checkpoint_every: 5_000,
            log_every: 100,
            seed: 0,
            env: EnvConfig::default(),
            actors: ActorMode::Local,
        }
    }
}

impl TrainConfig {
    pub fn validate(&self) -> Result<()> {
        ensure!(
            self.offline_steps + self.online_steps > 0,
            "nothing to do: offline and online steps are both 0"
        );
        ensure!(
            (1..=65_536).contains(&self.batch_size),
            "batch_size must be in 1..=65536"
        );
        ensure!(
            (1..=65_536).contains(&self.num_envs),
            "num_envs must be in 1..=65536"
        );
        ensure!(
            (1..=1_000).contains(&self.updates_per_step),
            "updates_per_step must be in 1..=1000"
        );
        ensure!(
            (1..=100_000_000).contains(&self.replay_capacity),
            "replay_capacity must be in 1..=1e8"
        );
        ensure!(
            self.eval_trials >= 1 && self.final_eval_trials >= 1,
            "evaluation needs ≥ 1 trial"
        );
        ensure!(self.log_every >= 1, "log_every must be ≥ 1");
        ensure!(
            self.actors == ActorMode::Local || self.online_steps > 0,
            "actors=remote needs online_steps > 0 (the budget remote actors' transitions fill)"
        );
        self.env
            .validate()
            .map_err(|e| invalid(format!("env: {e}")))
    }
}

/// One telemetry event, as stored in `metrics.jsonl` and streamed to watchers.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MetricEvent {
    pub key: String,
    pub value: f64,
    /// Updates done when the value was measured.
    pub step: u64,
    /// Seconds since the run started.
    pub time: f64,
}

/// Where metric events go (a JSONL file, the run store, a progress bar…).
pub trait MetricSink {
    fn record(&mut self, events: &[MetricEvent]) -> Result<()>;
}

impl<T: MetricSink + ?Sized> MetricSink for &mut T {
    fn record(&mut self, events: &[MetricEvent]) -> Result<()> {
        (**self).record(events)
    }
}

/// Records every event in two sinks, the first first (e.g. a JSONL file and TensorBoard).
pub struct TeeSink<A, B>(pub A, pub B);

impl<A: MetricSink, B: MetricSink> MetricSink for TeeSink<A, B> {
    fn record(&mut self, events: &[MetricEvent]) -> Result<()> {
        self.0.record(events)?;
        self.1.record(events)
    }
}

/// Counters and RNG state that, with the algorithm and replay, make a checkpoint exact.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct LoopState {
    /// Pretraining updates done (not counted in `updates`).
    #[serde(default)]
    pretrained: u64,
    updates: u64,
    env_steps: u64,
    online_batched_steps: u64,
    rng: RunRng,
    elapsed: f64,
}

/// Running means of training metrics between log events.
#[derive(Default)]
struct Window {
    sums: Vec<(String, f64, u64)>,
}

impl Window {
    fn add(&mut self, metrics: &[Metric]) {
        for (k, v) in metrics {
            match self.sums.iter_mut().find(|(n, _, _)| n == k) {
                Some(slot) => {
                    slot.1 += v;
                    slot.2 += 1;
                }
                None => self.sums.push((k.clone(), *v, 1)),
            }
        }
    }

    fn drain(&mut self, step: u64, time: f64) -> Vec<MetricEvent> {
        self.sums
            .drain(..)
            .map(|(key, s, n)| MetricEvent {
                key,
                value: s / n as f64,
                step,
                time,
            })
            .collect()
    }
}

/// The loop's handles.
pub struct Trainer<'a> {
    pub config: TrainConfig,
    pub algo: &'a mut dyn Algorithm,
    pub sink: &'a mut dyn MetricSink,
    /// Where checkpoints go (`DIR/step-N/`); `None` keeps none.
    pub checkpoint_dir: Option<PathBuf>,
    /// Called after every update and every batched environment step with (updates done, total
    /// updates planned); returning `false` stops the run with [`LearnerError::Cancelled`] (the
    /// latest checkpoint stays complete: checkpoints are written atomically).
    pub progress: &'a mut dyn FnMut(u64, u64) -> bool,
    /// Served between updates and environment steps: remote actors' action requests and pushed
    /// transitions. Required when `config.actors` is [`ActorMode::Remote`].
    pub actors: Option<&'a mut dyn ActorHub>,
}

/// Events of an evaluation report under `eval/…` keys; `eval/env_steps` says how many
/// environment steps the policy had seen (learning curves against experience, not updates).
pub fn eval_events(report: &EvalReport, step: u64, env_steps: u64, time: f64) -> Vec<MetricEvent> {
    let mut v = vec![
        ("eval/env_steps", env_steps as f64),
        ("eval/success_rate", report.success_rate),
        ("eval/theta_mae", report.theta.mae),
        ("eval/phi_mae", report.phi.mae),
        ("eval/theta_in_bounds", report.theta.in_bounds),
        ("eval/phi_in_bounds", report.phi.in_bounds),
        ("eval/theta_u_variation", report.theta.u_variation),
        ("eval/phi_u_variation", report.phi.u_variation),
    ];
    if let Some(m) = report.theta.msse {
        v.push(("eval/theta_msse", m));
    }
    if let Some(m) = report.phi.msse {
        v.push(("eval/phi_msse", m));
    }
    v.into_iter()
        .map(|(k, value)| MetricEvent {
            key: k.to_string(),
            value,
            step,
            time,
        })
        .collect()
}

impl Trainer<'_> {
    /// Evaluates the current policy with `trials` protocol trials.
    pub fn evaluate(&mut self, trials: usize) -> Result<EvalReport> {
        let label = self.algo.name().to_string();
        let mut policy = AlgoPolicy {
            algo: &mut *self.algo,
            rng: seeded(DEFAULT_EVAL_SEED ^ 0xE7A1),
            label,
        };
        let options = EvalOptions {
            env: self.config.env.clone(),
            trials,
            ..EvalOptions::default()
        };
        evaluate(&mut policy, &options).map_err(|e| invalid(format!("evaluation: {e}")))
    }

    /// Runs the whole schedule (resuming from `resume` if given) and returns the final evaluation.
    pub fn run(
        &mut self,
        dataset: Option<&Dataset>,
        env: Option<&mut dyn EnvSource>,
        resume: Option<&Path>,
    ) -> Result<EvalReport> {
        self.config.validate()?;
        let cfg = self.config.clone();
        ensure!(
            cfg.offline_steps == 0 || dataset.is_some(),
            "offline steps need a dataset"
        );
        let mut replay = ReplayBuffer::new(cfg.replay_capacity)?;
        let mut state = LoopState {
            pretrained: 0,
            updates: 0,
            env_steps: 0,
            online_batched_steps: 0,
            rng: seeded(cfg.seed),
            elapsed: 0.0,
        };
        if let Some(dir) = resume {
            self.algo.load(dir)?;
            replay = ReplayBuffer::load(&dir.join(REPLAY_FILE))?;
            let text = std::fs::read_to_string(dir.join(LOOP_FILE)).map_err(|source| {
                LearnerError::Io {
                    path: dir.join(LOOP_FILE),
                    source,
                }
            })?;
            state = serde_json::from_str(&text).map_err(|e| LearnerError::BadFile {
                path: dir.join(LOOP_FILE),
                message: e.to_string(),
            })?;
        } else if let Some(d) = dataset {
            replay.push_dataset(d)?;
        }
        let mut best = self.previous_best(resume.is_some(), state.updates)?;
        let started = Instant::now() - std::time::Duration::from_secs_f64(state.elapsed);
        let now = |s: &Instant| s.elapsed().as_secs_f64();
        let total_updates = cfg.offline_steps + cfg.online_steps * cfg.updates_per_step as u64;
        let mut window = Window::default();
        let device = Device::Cpu;
        let remote = cfg.actors == ActorMode::Remote;
        ensure!(
            !remote || self.actors.is_some(),
            "actors=remote needs a hub that receives remote actors' transitions (the learner service)"
        );
        let after_update = |this: &mut Self,
                            state: &mut LoopState,
                            replay: &mut ReplayBuffer,
                            window: &mut Window,
                            best: &mut Option<BestRecord>|
         -> Result<()> {
            if !(this.progress)(state.updates, total_updates) {
                return Err(LearnerError::Cancelled);
            }
            state.env_steps += this.serve_actors(replay, state.updates, None)? as u64;
            let t = now(&started);
            if state.updates.is_multiple_of(cfg.log_every) {
                let mut events = window.drain(state.updates, t);
                events.push(MetricEvent {
                    key: "replay/size".into(),
                    value: replay.len() as f64,
                    step: state.updates,
                    time: t,
                });
                if remote {
                    events.push(MetricEvent {
                        key: "actors/transitions".into(),
                        value: state.env_steps as f64,
                        step: state.updates,
                        time: t,
                    });
                }
                this.sink.record(&events)?;
            }
            if cfg.eval_every > 0
                && state.updates.is_multiple_of(cfg.eval_every)
                && state.updates < total_updates
            {
                let report = this.evaluate(cfg.eval_trials)?;
                this.sink.record(&eval_events(
                    &report,
                    state.updates,
                    state.env_steps,
                    now(&started),
                ))?;
                this.keep_if_best(report, state, best)?;
            }
            if cfg.checkpoint_every > 0
                && state.updates.is_multiple_of(cfg.checkpoint_every)
                && state.updates < total_updates
            {
                state.elapsed = now(&started);
                this.checkpoint(state, replay)?;
            }
            Ok(())
        };
        // Pretraining (before any offline update; a resumed run past it skips it).
        if state.updates == 0 && state.pretrained < cfg.pretrain_steps {
            while state.pretrained < cfg.pretrain_steps {
                let batch = replay.sample(cfg.batch_size, &mut state.rng, &device)?;
                let Some(m) = self.algo.pretrain_step(&batch, &mut state.rng)? else {
                    break;
                };
                state.pretrained += 1;
                if state.pretrained.is_multiple_of(cfg.log_every)
                    || state.pretrained == cfg.pretrain_steps
                {
                    let mut events: Vec<MetricEvent> = m
                        .into_iter()
                        .map(|(k, v)| MetricEvent {
                            key: format!("pretrain/{}", k.rsplit('/').next().unwrap_or(&k)),
                            value: v,
                            step: 0,
                            time: now(&started),
                        })
                        .collect();
                    events.push(MetricEvent {
                        key: "pretrain/steps".into(),
                        value: state.pretrained as f64,
                        step: 0,
                        time: now(&started),
                    });
                    self.sink.record(&events)?;
                }
            }
            self.algo.finish_pretraining()?;
        }
        // Offline phase.
        while state.updates < cfg.offline_steps {
            let batch = replay.sample(cfg.batch_size, &mut state.rng, &device)?;
            let m = self.algo.update(&batch, &mut state.rng)?;
            window.add(&m);
            state.updates += 1;
            after_update(self, &mut state, &mut replay, &mut window, &mut best)?;
        }
        // Online phase, fed by remote actors.
        if cfg.online_steps > 0 && remote {
            let per_step = cfg.num_envs as u64;
            let received_started = Instant::now();
            let received_at_start = state.env_steps;
            while state.online_batched_steps < cfg.online_steps {
                if !(self.progress)(state.updates, total_updates) {
                    return Err(LearnerError::Cancelled);
                }
                let added = self.serve_actors(&mut replay, state.updates, Some(REMOTE_POLL))?;
                state.env_steps += added as u64;
                let secs = received_started.elapsed().as_secs_f64();
                if added > 0 && secs > 0.0 {
                    let rate = (state.env_steps - received_at_start) as f64 / secs;
                    window.add(&[("perf/env_steps_per_s".to_string(), rate)]);
                }
                while state.online_batched_steps < cfg.online_steps
                    && state.env_steps >= (state.online_batched_steps + 1) * per_step
                {
                    state.online_batched_steps += 1;
                    if replay.len() < cfg.batch_size {
                        continue;
                    }
                    for _ in 0..cfg.updates_per_step {
                        let batch = replay.sample(cfg.batch_size, &mut state.rng, &device)?;
                        let m = self.algo.update(&batch, &mut state.rng)?;
                        window.add(&m);
                        state.updates += 1;
                        after_update(self, &mut state, &mut replay, &mut window, &mut best)?;
                    }
                }
            }
        }
        // Online phase on the run's own environments.
        if cfg.online_steps > 0 && !remote {
            let env = env.ok_or_else(|| invalid("online steps need an environment source"))?;
            ensure!(
                env.len() == cfg.num_envs,
                "environment source has {} instances, expected {}",
                env.len(),
                cfg.num_envs
            );
            let mut obs = env.reset()?.observations.clone();
            let mut actions = vec![0.0f32; cfg.num_envs * ACT_DIM];
            let mut returns = vec![0.0f64; cfg.num_envs];
            let batched_started = Instant::now();
            let steps_at_start = state.online_batched_steps;
            while state.online_batched_steps < cfg.online_steps {
                let warm = cfg.offline_steps == 0 && state.online_batched_steps < cfg.warmup_steps;
                if warm {
                    for a in actions.iter_mut() {
                        *a = state.rng.random_range(-1.0f32..=1.0);
                    }
                } else {
                    self.algo.act(&obs, &mut actions, &mut state.rng, true)?;
                }
                if !(self.progress)(state.updates, total_updates) {
                    return Err(LearnerError::Cancelled);
                }
                self.serve_actors(&mut replay, state.updates, None)?;
                let out = env.step(&actions)?;
                replay.push_env_step(&obs, &actions, out)?;
                for (i, ret) in returns.iter_mut().enumerate() {
                    if out.first[i] == 0 {
                        *ret += out.rewards[i] as f64;
                    }
                    if out.truncated[i] == 1 {
                        window.add(&[("train/episode_return".to_string(), *ret)]);
                        *ret = 0.0;
                    }
                }
                obs.copy_from_slice(&out.observations);
                state.online_batched_steps += 1;
                state.env_steps += cfg.num_envs as u64;
                let secs = batched_started.elapsed().as_secs_f64();
                if secs > 0.0 {
                    let rate = (state.online_batched_steps - steps_at_start) as f64
                        * cfg.num_envs as f64
                        / secs;
                    window.add(&[("perf/env_steps_per_s".to_string(), rate)]);
                }
                if replay.len() < cfg.batch_size {
                    continue;
                }
                for _ in 0..cfg.updates_per_step {
                    let batch = replay.sample(cfg.batch_size, &mut state.rng, &device)?;
                    let m = self.algo.update(&batch, &mut state.rng)?;
                    window.add(&m);
                    state.updates += 1;
                    after_update(self, &mut state, &mut replay, &mut window, &mut best)?;
                }
            }
        }
        let t = now(&started);
        let mut events = window.drain(state.updates, t);
        events.push(MetricEvent {
            key: "replay/size".into(),
            value: replay.len() as f64,
            step: state.updates,
            time: t,
        });
        if remote {
            events.push(MetricEvent {
                key: "actors/transitions".into(),
                value: state.env_steps as f64,
                step: state.updates,
                time: t,
            });
        }
        events.push(MetricEvent {
            key: "perf/updates_per_s".into(),
            value: state.updates as f64 / t.max(1e-9),
            step: state.updates,
            time: t,
        });
        self.sink.record(&events)?;
        state.elapsed = t;
        self.checkpoint(&state, &replay)?;
        let report = self.evaluate(cfg.final_eval_trials)?;
        self.sink.record(&eval_events(
            &report,
            state.updates,
            state.env_steps,
            now(&started),
        ))?;
        self.keep_if_best(report.clone(), &state, &mut best)?;
        Ok(report)
    }

    /// The best evaluation recorded in `DIR/best/` that this run keeps: none for a fresh start
    /// (a `best/` left by an earlier attempt that never checkpointed is removed), and on resume
    /// the recorded one unless it is newer than the resumed checkpoint (that part of the run is
    /// trained again, and its metric events are dropped too, so its best goes with it). An
    /// unreadable `best.json` is logged and replaced by the next evaluation.
    fn previous_best(&self, resuming: bool, resumed_updates: u64) -> Result<Option<BestRecord>> {
        let Some(root) = &self.checkpoint_dir else {
            return Ok(None);
        };
        let dir = root.join(BEST_DIR);
        if !dir.exists() {
            return Ok(None);
        }
        let kept = if resuming {
            match BestRecord::read(&dir) {
                Ok(record) if record.updates <= resumed_updates => Some(record),
                Ok(_) => None,
                Err(e) => {
                    tracing::warn!("{e}; the next evaluation writes a new best checkpoint");
                    None
                }
            }
        } else {
            None
        };
        if kept.is_none() {
            std::fs::remove_dir_all(&dir).map_err(|source| LearnerError::Io {
                path: dir.clone(),
                source,
            })?;
        }
        Ok(kept)
    }

    /// Writes `DIR/best/` when `report` beats `best` (and then remembers it).
    fn keep_if_best(
        &mut self,
        report: EvalReport,
        state: &LoopState,
        best: &mut Option<BestRecord>,
    ) -> Result<()> {
        let Some(root) = self.checkpoint_dir.clone() else {
            return Ok(());
        };
        let record = BestRecord {
            updates: state.updates,
            env_steps: state.env_steps,
            success_rate: report.success_rate,
            mean_mae: BestRecord::mean_mae_of(&report),
            report,
        };
        if best.as_ref().is_some_and(|b| !record.beats(b)) {
            return Ok(());
        }
        self.write_best(&root, &record)?;
        *best = Some(record);
        Ok(())
    }

    /// `DIR/best/` with the algorithm's files and `best.json`: written into a temporary
    /// directory, then swapped in with two renames (the old one moved aside first, since a
    /// directory cannot be renamed over a non-empty one), so `best/` is never half written.
    fn write_best(&mut self, root: &Path, record: &BestRecord) -> Result<()> {
        let io = |path: &Path, source| LearnerError::Io {
            path: path.to_path_buf(),
            source,
        };
        let final_dir = root.join(BEST_DIR);
        let tmp = root.join(".tmp-best");
        let old = root.join(".old-best");
        for stale in [&tmp, &old] {
            if stale.exists() {
                std::fs::remove_dir_all(stale).map_err(|e| io(stale, e))?;
            }
        }
        std::fs::create_dir_all(&tmp).map_err(|e| io(&tmp, e))?;
        self.algo.save(&tmp)?;
        let json = serde_json::to_string_pretty(record).map_err(|e| invalid(e.to_string()))?;
        std::fs::write(tmp.join(BEST_FILE), json).map_err(|e| io(&tmp, e))?;
        if final_dir.exists() {
            std::fs::rename(&final_dir, &old).map_err(|e| io(&final_dir, e))?;
        }
        std::fs::rename(&tmp, &final_dir).map_err(|e| io(&final_dir, e))?;
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(|e| io(&old, e))?;
        }
        Ok(())
    }

    /// Lends the algorithm and the replay to the actor hub, if there is one; returns the
    /// transitions it added.
    fn serve_actors(
        &mut self,
        replay: &mut ReplayBuffer,
        updates: u64,
        wait: Option<std::time::Duration>,
    ) -> Result<usize> {
        match self.actors.as_deref_mut() {
            Some(hub) => hub.serve(&mut *self.algo, replay, updates, wait),
            None => Ok(0),
        }
    }

    /// Writes `DIR/step-N/` atomically: a temporary directory renamed into place when complete.
    fn checkpoint(&mut self, state: &LoopState, replay: &ReplayBuffer) -> Result<()> {
        let Some(root) = &self.checkpoint_dir else {
            return Ok(());
        };
        let io = |path: &Path, source| LearnerError::Io {
            path: path.to_path_buf(),
            source,
        };
        let final_dir = root.join(format!("step-{:09}", state.updates));
        let tmp = root.join(format!(".tmp-step-{:09}", state.updates));
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(|e| io(&tmp, e))?;
        }
        std::fs::create_dir_all(&tmp).map_err(|e| io(&tmp, e))?;
        self.algo.save(&tmp)?;
        replay.save(&tmp.join(REPLAY_FILE))?;
        let json = serde_json::to_string_pretty(state).map_err(|e| invalid(e.to_string()))?;
        std::fs::write(tmp.join(LOOP_FILE), json).map_err(|e| io(&tmp, e))?;
        if final_dir.exists() {
            std::fs::remove_dir_all(&final_dir).map_err(|e| io(&final_dir, e))?;
        }
        std::fs::rename(&tmp, &final_dir).map_err(|e| io(&final_dir, e))?;
        Ok(())
    }
}

/// The best checkpoint's directory under a checkpoint directory (`DIR/best/`).
pub const BEST_DIR: &str = "best";
/// The record of the best checkpoint, inside [`BEST_DIR`].
pub const BEST_FILE: &str = "best.json";
/// The loop state of a `step-N/` checkpoint.
pub const LOOP_FILE: &str = "loop.json";
/// The replay buffer of a `step-N/` checkpoint.
pub const REPLAY_FILE: &str = "replay.safetensors";

/// `best.json`: which evaluation made `best/` the best so far.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BestRecord {
    /// Updates the policy had (the evaluation's step).
    pub updates: u64,
    /// Environment steps it had seen.
    pub env_steps: u64,
    pub success_rate: f64,
    /// Mean of the θ and φ MAE [rad]; `None` when not a number.
    pub mean_mae: Option<f64>,
    /// The whole evaluation (the `eval --json` schema), with the trials it had (periodic
    /// evaluations have `eval_trials`, the final one `final_eval_trials`).
    pub report: EvalReport,
}

impl BestRecord {
    /// The tie-breaker of [`BestRecord::beats`]: mean of θ and φ MAE, `None` if not finite.
    pub fn mean_mae_of(report: &EvalReport) -> Option<f64> {
        Some(0.5 * (report.theta.mae + report.phi.mae)).filter(|m| m.is_finite())
    }

    /// The rule for a new best: a higher success rate; at an equal success rate, a lower mean
    /// θ/φ MAE (a MAE that is not a number loses to any number). A full tie keeps the earlier
    /// one, so the best moves only for a real improvement.
    pub fn beats(&self, other: &BestRecord) -> bool {
        if self.success_rate != other.success_rate {
            return self.success_rate > other.success_rate;
        }
        match (self.mean_mae, other.mean_mae) {
            (Some(a), Some(b)) => a < b,
            (Some(_), None) => true,
            (None, _) => false,
        }
    }

    /// Reads `dir/best.json`.
    pub fn read(dir: &Path) -> Result<BestRecord> {
        let path = dir.join(BEST_FILE);
        let text = std::fs::read_to_string(&path).map_err(|source| LearnerError::Io {
            path: path.clone(),
            source,
        })?;
        serde_json::from_str(&text).map_err(|e| LearnerError::BadFile {
            path,
            message: e.to_string(),
        })
    }
}

/// Whether the `step-N/` checkpoint `dir` ends the schedule of `config` (its loop state has
/// every offline update and every online step done): the final evaluation belongs to it.
pub fn checkpoint_is_final(dir: &Path, config: &TrainConfig) -> Result<bool> {
    let path = dir.join(LOOP_FILE);
    let text = std::fs::read_to_string(&path).map_err(|source| LearnerError::Io {
        path: path.clone(),
        source,
    })?;
    let state: LoopState = serde_json::from_str(&text).map_err(|e| LearnerError::BadFile {
        path,
        message: e.to_string(),
    })?;
    Ok(state.updates >= config.offline_steps && state.online_batched_steps >= config.online_steps)
}

/// The newest complete checkpoint under `dir` (`step-N/` directories; temporaries and `best/`
/// are ignored).
pub fn latest_checkpoint(dir: &Path) -> Option<PathBuf> {
    let mut steps: Vec<PathBuf> = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("step-"))
        })
        .collect();
    steps.sort();
    steps.pop()
}

/// A sink that appends JSON lines to a file.
pub struct JsonlSink {
    file: std::io::BufWriter<std::fs::File>,
    path: PathBuf,
    /// Every event recorded so far (for reports and plots at the end).
    pub events: Vec<MetricEvent>,
}

impl JsonlSink {
    pub fn create(path: &Path) -> Result<JsonlSink> {
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(|source| LearnerError::Io {
                path: path.to_path_buf(),
                source,
            })?;
        Ok(JsonlSink {
            file: std::io::BufWriter::new(file),
            path: path.to_path_buf(),
            events: Vec::new(),
        })
    }
}

impl MetricSink for JsonlSink {
    fn record(&mut self, events: &[MetricEvent]) -> Result<()> {
        use std::io::Write;
        for e in events {
            let line = serde_json::to_string(e).map_err(|e| invalid(e.to_string()))?;
            writeln!(self.file, "{line}").map_err(|source| LearnerError::Io {
                path: self.path.clone(),
                source,
            })?;
        }
        self.file.flush().map_err(|source| LearnerError::Io {
            path: self.path.clone(),
            source,
        })?;
        self.events.extend_from_slice(events);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algos::bc::{Bc, BcConfig};
    use crate::datagen;
    use crate::env::LocalEnv;

    struct Memory(Vec<MetricEvent>);
    impl MetricSink for Memory {
        fn record(&mut self, events: &[MetricEvent]) -> Result<()> {
            self.0.extend_from_slice(events);
            Ok(())
        }
    }

    fn small_bc(seed: u64) -> Bc {
        let mut cfg = BcConfig::default();
        cfg.set("hidden", "32x2").unwrap();
        Bc::new(cfg, &mut seeded(seed)).unwrap()
    }

    fn config() -> TrainConfig {
        TrainConfig {
            offline_steps: 40,
            batch_size: 32,
            eval_every: 0,
            eval_trials: 4,
            final_eval_trials: 4,
            checkpoint_every: 20,
            log_every: 10,
            replay_capacity: 10_000,
            ..TrainConfig::default()
        }
    }

    fn losses(events: &[MetricEvent]) -> Vec<(u64, f64)> {
        events
            .iter()
            .filter(|e| e.key == "train/bc_loss")
            .map(|e| (e.step, e.value))
            .collect()
    }

    #[test]
    fn resume_from_a_checkpoint_continues_exactly() {
        let dataset = datagen::generate(
            &datagen::DatasetSpec {
                episodes: 4,
                parallel: 4,
                ..datagen::preset("fl-noisy").unwrap()
            },
            |_| true,
        )
        .unwrap();
        let dir = std::env::temp_dir().join(format!("gyro-train-{}", std::process::id()));
        let (a_dir, b_dir) = (dir.join("a"), dir.join("b"));
        std::fs::create_dir_all(&a_dir).unwrap();
        std::fs::create_dir_all(&b_dir).unwrap();
        let mut algo = small_bc(1);
        let mut sink = Memory(vec![]);
        let mut progress = |_: u64, _: u64| true;
        let full = Trainer {
            config: config(),
            algo: &mut algo,
            sink: &mut sink,
            checkpoint_dir: Some(a_dir.clone()),
            progress: &mut progress,
            actors: None,
        }
        .run(Some(&dataset), None, None)
        .unwrap();
        let full_losses = losses(&sink.0);
        assert_eq!(
            full_losses.iter().map(|l| l.0).collect::<Vec<_>>(),
            [10, 20, 30, 40]
        );
        // A fresh algorithm (different init seed) resumed from step 20 reproduces steps 30 and 40.
        let mut resumed = small_bc(99);
        let mut sink_b = Memory(vec![]);
        let report = Trainer {
            config: config(),
            algo: &mut resumed,
            sink: &mut sink_b,
            checkpoint_dir: Some(b_dir.clone()),
            progress: &mut progress,
            actors: None,
        }
        .run(Some(&dataset), None, Some(&a_dir.join("step-000000020")))
        .unwrap();
        assert_eq!(losses(&sink_b.0), full_losses[2..].to_vec());
        assert_eq!(report, full);
        assert_eq!(
            latest_checkpoint(&a_dir),
            Some(a_dir.join("step-000000040"))
        );
        // A truncated checkpoint is an error, not a panic, and nothing is half-read.
        let ckpt = a_dir.join("step-000000040");
        let replay = ckpt.join("replay.safetensors");
        let bytes = std::fs::read(&replay).unwrap();
        std::fs::write(&replay, &bytes[..bytes.len() / 2]).unwrap();
        let mut again = small_bc(3);
        let err = Trainer {
            config: config(),
            algo: &mut again,
            sink: &mut Memory(vec![]),
            checkpoint_dir: None,
            progress: &mut progress,
            actors: None,
        }
        .run(Some(&dataset), None, Some(&ckpt))
        .unwrap_err();
        assert!(err.to_string().contains("replay"), "{err}");
        std::fs::remove_dir_all(&dir).ok();
    }

    /// `best/` is written whenever an evaluation beats the best so far, and writing it changes
    /// nothing the run measures: the same events and report as a run without checkpoints.
    #[test]
    fn the_best_checkpoint_follows_the_rule_and_changes_no_training_number() {
        let dataset = datagen::generate(
            &datagen::DatasetSpec {
                episodes: 4,
                parallel: 4,
                ..datagen::preset("fl-noisy").unwrap()
            },
            |_| true,
        )
        .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let cfg = TrainConfig {
            eval_every: 10,
            ..config()
        };
        let mut progress = |_: u64, _: u64| true;
        let mut train = |checkpoint_dir: Option<PathBuf>| {
            let mut algo = small_bc(5);
            let mut sink = Memory(vec![]);
            let report = Trainer {
                config: cfg.clone(),
                algo: &mut algo,
                sink: &mut sink,
                checkpoint_dir,
                progress: &mut progress,
                actors: None,
            }
            .run(Some(&dataset), None, None)
            .unwrap();
            // Everything but the wall-clock rates.
            let events: Vec<(String, u64, f64)> = sink
                .0
                .into_iter()
                .filter(|e| !e.key.starts_with("perf/"))
                .map(|e| (e.key, e.step, e.value))
                .collect();
            (report, events)
        };
        let (plain, plain_events) = train(None);
        let (with_best, events) = train(Some(dir.path().to_path_buf()));
        assert_eq!(with_best, plain);
        assert_eq!(events, plain_events);

        // The recorded best is the evaluation the rule picks among the run's evaluations.
        let value = |key: &str, step: u64| {
            events
                .iter()
                .find(|e| e.0 == key && e.1 == step)
                .map(|e| e.2)
                .unwrap()
        };
        let evaluations: Vec<(u64, f64, f64)> = events
            .iter()
            .filter(|e| e.0 == "eval/success_rate")
            .map(|e| {
                let mae = 0.5 * (value("eval/theta_mae", e.1) + value("eval/phi_mae", e.1));
                (e.1, e.2, mae)
            })
            .collect();
        assert_eq!(
            evaluations.iter().map(|e| e.0).collect::<Vec<_>>(),
            [10, 20, 30, 40]
        );
        let mut expected = evaluations[0];
        for e in &evaluations[1..] {
            if e.1 > expected.1 || (e.1 == expected.1 && e.2 < expected.2) {
                expected = *e;
            }
        }
        let best = BestRecord::read(&dir.path().join(BEST_DIR)).unwrap();
        assert_eq!(best.updates, expected.0);
        assert_eq!(best.success_rate, expected.1);
        assert!((best.mean_mae.unwrap() - expected.2).abs() < 1e-12);
        // Only the policy: no replay, no loop state; and `best/` is no resumable checkpoint.
        let best_dir = dir.path().join(BEST_DIR);
        assert!(!best_dir.join(REPLAY_FILE).exists() && !best_dir.join(LOOP_FILE).exists());
        assert_eq!(
            latest_checkpoint(dir.path()),
            Some(dir.path().join("step-000000040"))
        );
        let final_ckpt = dir.path().join("step-000000040");
        assert!(checkpoint_is_final(&final_ckpt, &cfg).unwrap());
        assert!(!checkpoint_is_final(&dir.path().join("step-000000020"), &cfg).unwrap());
        // A run interrupted after step 20 (its later checkpoints lost, `best/` perhaps newer)
        // resumes to the same best as the uninterrupted run.
        let resumed = tempfile::tempdir().unwrap();
        copy_dir(dir.path(), resumed.path());
        std::fs::remove_dir_all(resumed.path().join("step-000000040")).unwrap();
        let mut algo = small_bc(77);
        let again = Trainer {
            config: cfg.clone(),
            algo: &mut algo,
            sink: &mut Memory(vec![]),
            checkpoint_dir: Some(resumed.path().to_path_buf()),
            progress: &mut |_, _| true,
            actors: None,
        }
        .run(
            Some(&dataset),
            None,
            Some(&resumed.path().join("step-000000020")),
        )
        .unwrap();
        assert_eq!(again, plain);
        assert_eq!(
            BestRecord::read(&resumed.path().join(BEST_DIR)).unwrap(),
            best
        );
        // What a resume keeps of a recorded best: one from before the resumed checkpoint; a
        // newer one is removed (that part is trained again), and so is any on a fresh start.
        let keep = |resuming: bool, updates: u64| {
            let mut algo = small_bc(78);
            Trainer {
                config: config(),
                algo: &mut algo,
                sink: &mut Memory(vec![]),
                checkpoint_dir: Some(resumed.path().to_path_buf()),
                progress: &mut |_, _| true,
                actors: None,
            }
            .previous_best(resuming, updates)
            .unwrap()
        };
        assert_eq!(keep(true, best.updates).as_ref(), Some(&best));
        assert_eq!(keep(true, best.updates - 1), None);
        assert!(!resumed.path().join(BEST_DIR).exists());
        copy_dir(&dir.path().join(BEST_DIR), &resumed.path().join(BEST_DIR));
        assert_eq!(keep(false, 40), None);
        assert!(!resumed.path().join(BEST_DIR).exists());
        // The best policy acts as the algorithm did when it was evaluated: the same actions as
        // the step checkpoint of that update count, when there is one.
        if best.updates.is_multiple_of(cfg.checkpoint_every) {
            let obs = [0.1f32; 18];
            let mut a = small_bc(11);
            let mut b = small_bc(12);
            a.load(&best_dir).unwrap();
            b.load(&dir.path().join(format!("step-{:09}", best.updates)))
                .unwrap();
            let (mut x, mut y) = ([0.0f32; 4], [0.0f32; 4]);
            a.act(&obs, &mut x, &mut seeded(0), false).unwrap();
            b.act(&obs, &mut y, &mut seeded(0), false).unwrap();
            assert_eq!(x, y);
        }
    }

    fn copy_dir(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).unwrap();
        for entry in std::fs::read_dir(from).unwrap() {
            let path = entry.unwrap().path();
            let target = to.join(path.file_name().unwrap());
            if path.is_dir() {
                copy_dir(&path, &target);
            } else {
                std::fs::copy(&path, &target).unwrap();
            }
        }
    }

    #[test]
    fn the_rule_for_a_new_best() {
        let report = |success_rate: f64, mae: f64| {
            let mut r: EvalReport = serde_json::from_value(serde_json::json!({
                "trials": 4, "success_rate": success_rate,
                "theta": {"mae": 0.0, "msse": null, "in_bounds": 0.0, "unsteady": 1.0,
                          "rise_time": null, "settling_time": null, "u_mean": 0.0,
                          "u_variation": 0.0, "u_variation_per_sample": 0.0},
                "phi": {"mae": 0.0, "msse": null, "in_bounds": 0.0, "unsteady": 1.0,
                        "rise_time": null, "settling_time": null, "u_mean": 0.0,
                        "u_variation": 0.0, "u_variation_per_sample": 0.0}
            }))
            .unwrap();
            (r.theta.mae, r.phi.mae) = (mae, mae);
            BestRecord {
                updates: 0,
                env_steps: 0,
                success_rate,
                mean_mae: BestRecord::mean_mae_of(&r),
                report: r,
            }
        };
        assert!(report(0.5, 0.9).beats(&report(0.4, 0.1)));
        assert!(!report(0.4, 0.1).beats(&report(0.5, 0.9)));
        assert!(report(0.5, 0.1).beats(&report(0.5, 0.2)));
        assert!(
            !report(0.5, 0.2).beats(&report(0.5, 0.2)),
            "a tie keeps the earlier"
        );
        assert!(report(0.5, 0.2).beats(&report(0.5, f64::NAN)));
        assert!(!report(0.5, f64::NAN).beats(&report(0.5, 0.2)));
    }

    /// A hub that plays a remote actor: each call steps its own env with the run's policy and
    /// pushes the transitions.
    struct ActorInHub {
        env: LocalEnv,
        obs: Vec<f32>,
        rng: RunRng,
        calls: usize,
    }

    impl ActorHub for ActorInHub {
        fn serve(
            &mut self,
            algo: &mut dyn Algorithm,
            replay: &mut ReplayBuffer,
            _updates: u64,
            wait: Option<std::time::Duration>,
        ) -> Result<usize> {
            self.calls += 1;
            if wait.is_none() {
                return Ok(0);
            }
            let mut actions = vec![0.0; self.env.len() * ACT_DIM];
            algo.act(&self.obs, &mut actions, &mut self.rng, true)?;
            let out = self.env.step(&actions)?;
            let added = replay.push_env_step(&self.obs, &actions, out)?;
            self.obs.copy_from_slice(&out.observations);
            Ok(added)
        }
    }

    #[test]
    fn remote_online_phase_updates_as_transitions_arrive() {
        let mut algo = small_bc(4);
        let mut sink = Memory(vec![]);
        let mut env = LocalEnv::new(EnvConfig::default(), 4, 6, 1).unwrap();
        let obs = env.reset().unwrap().observations.clone();
        let mut hub = ActorInHub {
            env,
            obs,
            rng: seeded(9),
            calls: 0,
        };
        let mut progress = |_: u64, _: u64| true;
        let cfg = TrainConfig {
            offline_steps: 0,
            online_steps: 30,
            num_envs: 8,
            updates_per_step: 2,
            checkpoint_every: 0,
            actors: ActorMode::Remote,
            ..config()
        };
        // Without a hub the run cannot start.
        let err = Trainer {
            config: cfg.clone(),
            algo: &mut algo,
            sink: &mut sink,
            checkpoint_dir: None,
            progress: &mut progress,
            actors: None,
        }
        .run(None, None, None)
        .unwrap_err();
        assert!(err.to_string().contains("actors=remote"), "{err}");
        Trainer {
            config: cfg,
            algo: &mut algo,
            sink: &mut sink,
            checkpoint_dir: None,
            progress: &mut progress,
            actors: Some(&mut hub),
        }
        .run(None, None, None)
        .unwrap();
        // 30 budget steps of 8 transitions: the hub's 4-env steps give 4 each (minus resets),
        // so about 60 serving calls fill it; every full 8 brings 2 updates once 32 are stored.
        let last = |key: &str| {
            sink.0
                .iter()
                .rfind(|e| e.key == key)
                .map(|e| (e.step, e.value))
                .unwrap()
        };
        let (step, received) = last("actors/transitions");
        assert!(received >= 240.0, "{received}");
        let (final_step, size) = last("replay/size");
        assert!(size >= 240.0 && size <= received, "{size}");
        // Budget steps before the replay holds a batch (32) make no updates: the first 3 (8, 16
        // and 24 stored).
        assert_eq!(final_step, (30 - 3) * 2);
        assert!(step <= final_step);
        assert!(hub.calls > 60, "{}", hub.calls);
    }

    #[test]
    fn online_phase_collects_transitions_and_logs_returns() {
        let mut algo = small_bc(2);
        let mut sink = Memory(vec![]);
        let mut env = LocalEnv::new(EnvConfig::default(), 4, 5, 1).unwrap();
        let mut progress = |_: u64, _: u64| true;
        let cfg = TrainConfig {
            offline_steps: 0,
            online_steps: 120,
            num_envs: 4,
            warmup_steps: 20,
            checkpoint_every: 0,
            ..config()
        };
        Trainer {
            config: cfg,
            algo: &mut algo,
            sink: &mut sink,
            checkpoint_dir: None,
            progress: &mut progress,
            actors: None,
        }
        .run(None, Some(&mut env), None)
        .unwrap();
        // 120 batched steps × 4 envs, minus the 4 reset steps whose actions were ignored.
        let size = sink
            .0
            .iter()
            .filter(|e| e.key == "replay/size")
            .map(|e| e.value)
            .next_back()
            .unwrap();
        assert_eq!(size, (120 * 4 - 4) as f64);
        assert!(sink.0.iter().any(|e| e.key == "train/episode_return"));
        assert!(sink.0.iter().any(|e| e.key == "eval/success_rate"));
    }
}
