//! A planned run, trained into its run directory: the dataset, the environment source, the
//! algorithm, the shared training loop, then the reports and plots. The CLI (`gyro-server train`)
//! and the learner service both call [`execute`]; what differs between them — where metric events
//! go, how a stop is asked for, remote actors, remote simulator servers — comes in through
//! [`RunHooks`].
//!
//! A run directory holds `run.json` (the spec, the algorithm and every setting: enough to rebuild
//! the run and load its checkpoints), `metrics.jsonl` (one event per line: key, value, step,
//! time), `checkpoints/step-N/` (exact, for resuming), `checkpoints/best/` (the best evaluation's
//! policy, for serving: [`super::checkpoints`]), `report.json` (the `eval --json` schema),
//! `report.md` (the spec §9 table), `learning_curve.svg` and `step_response.svg`; the caller adds
//! its TensorBoard files.

use std::io::Write;
use std::path::{Path, PathBuf};

use gyro_sim::{EnvConfig, EvalReport, Scenario};
use serde::{Deserialize, Serialize};

use crate::actors::{ActorHub, ActorMode};
use crate::algo::{AlgoPolicy, Algorithm};
use crate::algos::registry;
use crate::datagen;
use crate::env::EnvSource;
use crate::error::{invalid, LearnerError, Result};
use crate::rng::seeded;
use crate::train::{latest_checkpoint, MetricEvent, MetricSink, TrainConfig, Trainer};
use crate::Dataset;

use super::spec::{DataChoice, Plan, RunSpec};

/// What `run.json` records.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunFile {
    pub algo: String,
    pub algo_config: serde_json::Value,
    pub train: TrainConfig,
    pub dataset: Option<String>,
    /// The spec the run was started from, defaults filled in (absent in runs of older versions).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub spec: Option<RunSpec>,
}

impl RunFile {
    /// The run's method in comparisons: the registry's label of its algorithm and configuration,
    /// and the randomization when it is not the nominal model. Seeds of one method share it.
    pub fn label(&self) -> String {
        let mut label = registry::lookup(&self.algo)
            .and_then(|e| e.label(&self.algo_config))
            .unwrap_or_else(|_| self.algo.clone());
        let randomization = self.train.env.randomization;
        if randomization != gyro_sim::config::Randomization::None {
            label = format!("{label} [{}]", randomization.name());
        }
        label
    }
}

/// A run directory and the checkpoint it resumes from.
pub struct RunDir {
    pub dir: PathBuf,
    pub checkpoints: PathBuf,
    /// The latest complete checkpoint, when the run has one.
    pub resume: Option<PathBuf>,
    /// Its update count.
    pub resume_step: Option<u64>,
}

/// The update count of a checkpoint directory `step-N`.
pub fn checkpoint_step(dir: &Path) -> Option<u64> {
    dir.file_name()?
        .to_str()?
        .strip_prefix("step-")?
        .parse()
        .ok()
}

impl RunDir {
    /// Creates `dir` (and its checkpoint folder) or opens it, finding the checkpoint to resume.
    pub fn open(dir: &Path) -> Result<RunDir> {
        let checkpoints = dir.join("checkpoints");
        std::fs::create_dir_all(&checkpoints).map_err(|source| LearnerError::Io {
            path: checkpoints.clone(),
            source,
        })?;
        let resume = latest_checkpoint(&checkpoints).filter(|c| checkpoint_step(c).is_some());
        let resume_step = resume.as_deref().and_then(checkpoint_step);
        Ok(RunDir {
            dir: dir.to_path_buf(),
            checkpoints,
            resume,
            resume_step,
        })
    }

    pub fn metrics_path(&self) -> PathBuf {
        self.dir.join("metrics.jsonl")
    }

    /// Keeps the events of `metrics.jsonl` up to the resumed checkpoint (all of them are measured
    /// again after it), or none for a fresh start. For callers whose only record is that file.
    pub fn keep_metrics_through_resume(&self) -> Result<()> {
        let path = self.metrics_path();
        let kept: Vec<String> = match std::fs::read_to_string(&path) {
            Ok(text) => text
                .lines()
                .filter(|line| {
                    let step = serde_json::from_str::<serde_json::Value>(line)
                        .ok()
                        .and_then(|v| v.get("step")?.as_u64());
                    matches!((step, self.resume_step), (Some(s), Some(r)) if s <= r)
                })
                .map(str::to_string)
                .collect(),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
            Err(source) => return Err(LearnerError::Io { path, source }),
        };
        write_atomically(&path, &kept.join("\n"))
    }
}

fn write_atomically(path: &Path, text: &str) -> Result<()> {
    let tmp = path.with_extension("tmp");
    let io = |source| LearnerError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut file = std::fs::File::create(&tmp).map_err(io)?;
    file.write_all(text.as_bytes()).map_err(io)?;
    if !text.is_empty() && !text.ends_with('\n') {
        file.write_all(b"\n").map_err(io)?;
    }
    file.sync_all().map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}

fn write_file(path: &Path, text: &str) -> Result<()> {
    std::fs::write(path, text).map_err(|source| LearnerError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Builds the online phase's environments: (environment, instances, seed) → a source.
pub type EnvFactory<'a> = &'a dyn Fn(&EnvConfig, usize, u64) -> Result<Box<dyn EnvSource>>;

/// What the caller of [`execute`] decides.
pub struct RunHooks<'a> {
    /// Where metric events go (the run's `metrics.jsonl` among them).
    pub sink: &'a mut dyn MetricSink,
    /// Called with (updates done, updates planned) after every update and environment step, and
    /// while a preset dataset is generated; `false` stops the run ([`LearnerError::Cancelled`]).
    pub progress: &'a mut dyn FnMut(u64, u64) -> bool,
    /// Remote actors' requests, for runs with `actors=remote` (and Act on local runs).
    pub actors: Option<&'a mut dyn ActorHub>,
    /// The online environments (in process, or remote simulator servers).
    pub env: EnvFactory<'a>,
    /// Put before the run's label in report titles (a run id, or nothing).
    pub title_prefix: String,
}

/// The in-process simulator, the default environment source.
pub fn local_env(env: &EnvConfig, num_envs: usize, seed: u64) -> Result<Box<dyn EnvSource>> {
    Ok(Box::new(crate::env::LocalEnv::new(
        env.clone(),
        num_envs,
        seed,
        1,
    )?))
}

/// The dataset a plan names, generated or loaded.
fn load_data(plan: &Plan, progress: &mut dyn FnMut(u64, u64) -> bool) -> Result<Option<Dataset>> {
    let total = plan.total_steps();
    Ok(match &plan.data {
        DataChoice::None => None,
        DataChoice::Preset(p) => Some(datagen::generate(p, |_| progress(0, total))?),
        DataChoice::File(path) => Some(Dataset::load(path)?),
    })
}

/// Trains the planned run in `run_dir` (resuming from its checkpoint), writes its reports and
/// plots, and returns the final evaluation.
pub fn execute(plan: &Plan, run_dir: &RunDir, hooks: RunHooks<'_>) -> Result<EvalReport> {
    let RunHooks {
        sink,
        progress,
        actors,
        env: make_env,
        title_prefix,
    } = hooks;
    let dataset = load_data(plan, progress)?;
    if !progress(0, plan.total_steps()) {
        return Err(LearnerError::Cancelled);
    }
    let mut train = plan.train.clone();
    let base = dataset
        .as_ref()
        .map_or_else(EnvConfig::default, |d| d.meta.env_config.clone());
    train.env = plan.env_for(&base).map_err(invalid)?;
    let seed = train.seed;
    let mut algo = registry::build_from_config(plan.algo, &plan.algo_config, seed)?;
    let run_file = RunFile {
        algo: plan.algo.name.to_string(),
        algo_config: plan.algo_config.clone(),
        train: train.clone(),
        dataset: plan.spec.dataset.clone(),
        spec: Some(plan.spec.clone()),
    };
    let text = serde_json::to_string_pretty(&run_file).map_err(|e| invalid(e.to_string()))?;
    write_file(&run_dir.dir.join("run.json"), &text)?;
    let mut env = if train.online_steps == 0 || train.actors == ActorMode::Remote {
        None
    } else {
        Some(make_env(&train.env, train.num_envs, seed)?)
    };
    let report = Trainer {
        config: train.clone(),
        algo: algo.as_mut(),
        sink: &mut *sink,
        checkpoint_dir: Some(run_dir.checkpoints.clone()),
        progress: &mut *progress,
        actors: actors.map(|a| a as &mut dyn ActorHub),
    }
    .run(
        dataset.as_ref(),
        env.as_mut().map(|e| e.as_mut() as &mut dyn EnvSource),
        run_dir.resume.as_deref(),
    )?;
    let label = run_file.label();
    let text = serde_json::to_string_pretty(&report).map_err(|e| invalid(e.to_string()))?;
    write_file(&run_dir.dir.join("report.json"), &text)?;
    let title = format!(
        "{title_prefix}{label} · seed {seed} · {} offline + {} online steps",
        train.offline_steps, train.online_steps
    );
    write_file(&run_dir.dir.join("report.md"), &report.to_table(&title))?;
    // Plots are a convenience: a failure is logged, the run still finished.
    if let Err(e) = write_plots(run_dir, algo.as_mut(), &format!("{title_prefix}{label}")) {
        tracing::warn!(run = %run_dir.dir.display(), "plots not written: {e}");
    }
    Ok(report)
}

/// `learning_curve.svg` (evaluation success rate from `metrics.jsonl`) and `step_response.svg`
/// (the `step` scenario with the trained policy).
fn write_plots(run_dir: &RunDir, algo: &mut dyn Algorithm, label: &str) -> Result<()> {
    let curve: Vec<(f64, f64)> = read_metrics(&run_dir.metrics_path())?
        .iter()
        .filter(|e| e.key == "eval/success_rate")
        .map(|e| (e.step as f64, e.value))
        .collect();
    crate::plot::learning_curve(
        &run_dir.dir.join("learning_curve.svg"),
        &curve,
        &format!("{label} success rate"),
    )?;
    let mut policy = AlgoPolicy {
        algo,
        rng: seeded(1),
        label: label.to_string(),
    };
    let traj = Scenario::by_name("step")
        .and_then(|s| s.rollout(&mut policy, |_| {}))
        .map_err(|e| invalid(format!("step response: {e}")))?;
    crate::plot::step_response(
        &run_dir.dir.join("step_response.svg"),
        &traj,
        &format!("step — {label}"),
    )
}

/// The events of a `metrics.jsonl` file (lines that are not events, e.g. a value that was not
/// finite, are skipped).
pub fn read_metrics(path: &Path) -> Result<Vec<MetricEvent>> {
    let text = std::fs::read_to_string(path).map_err(|source| LearnerError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    Ok(text
        .lines()
        .filter_map(|l| serde_json::from_str::<MetricEvent>(l).ok())
        .collect())
}

/// Reads `run.json` of a run directory.
pub fn read_run_file(dir: &Path) -> Result<RunFile> {
    let path = dir.join("run.json");
    let text = std::fs::read_to_string(&path).map_err(|_| {
        invalid(format!(
            "{} is not a run directory (no run.json)",
            dir.display()
        ))
    })?;
    serde_json::from_str(&text).map_err(|e| LearnerError::BadFile {
        path: path.clone(),
        message: e.to_string(),
    })
}

/// Rebuilds the algorithm a run directory describes and loads its latest checkpoint; returns it
/// with the run file and the checkpoint's path.
pub fn load_trained(dir: &Path) -> Result<(Box<dyn Algorithm>, RunFile, PathBuf)> {
    let run = read_run_file(dir)?;
    let mut algo = registry::from_recorded(&run.algo, &run.algo_config)?;
    let checkpoint = latest_checkpoint(&dir.join("checkpoints"))
        .ok_or_else(|| invalid(format!("{} has no checkpoint", dir.display())))?;
    algo.load(&checkpoint)?;
    Ok((algo, run, checkpoint))
}

#[cfg(test)]
mod tests {
    use super::*;
    use gyro_sim::config::Randomization;

    /// The label of a run whose `run.json` holds the configuration the real builder records.
    fn label_of(algo: &str, settings: &[(&str, &str)], randomization: Randomization) -> String {
        let settings: Vec<(String, String)> = settings
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        let (_, algo_config) = registry::build(algo, &settings, 0).unwrap();
        let mut train = TrainConfig::default();
        train.env.randomization = randomization;
        RunFile {
            algo: algo.into(),
            algo_config,
            train,
            dataset: None,
            spec: None,
        }
        .label()
    }

    #[test]
    fn methods_get_distinct_labels_and_seeds_share_one() {
        let none = Randomization::None;
        assert_eq!(label_of("td3", &[], none), "td3");
        assert_eq!(label_of("td3", &[("preset", "report")], none), "td3-report");
        assert_eq!(label_of("sac", &[("hidden", "32x2")], none), "sac");
        assert_eq!(
            label_of(
                "parpi",
                &[("hidden", "32x2"), ("discrepancy", "hinge")],
                none
            ),
            "parpi-hinge"
        );
        assert_eq!(
            label_of(
                "parpi",
                &[("hidden", "32x2"), ("critic", "sql"), ("offline", "true")],
                none
            ),
            "parpi-wd-sn-sql-brac"
        );
        let parpi = |settings: &[(&str, &str)]| {
            let mut all = vec![("hidden", "32x2")];
            all.extend_from_slice(settings);
            label_of("parpi", &all, none)
        };
        assert_eq!(parpi(&[("discrepancy", "wd-gp")]), "parpi-wd-gp");
        assert_eq!(
            parpi(&[("discrepancy", "wd-gp"), ("gp_weight", "0.1")]),
            "parpi-wd-gp@0.1"
        );
        assert_eq!(
            parpi(&[
                ("discrepancy", "wd-gp"),
                ("gp_center", "0"),
                ("gp_weight", "0.01")
            ]),
            "parpi-wd-gp0@0.01"
        );
        // The penalty's settings do not rename the other discrepancies; η does.
        assert_eq!(
            parpi(&[("gp_weight", "0.1"), ("langevin_step", "0.0015")]),
            "parpi-wd-sn η=0.0015"
        );
        assert_eq!(
            label_of(
                "trqam",
                &[("hidden", "32x2"), ("lambda_mode", "external")],
                none
            ),
            "trqam-external"
        );
        assert_eq!(label_of("trqam", &[("hidden", "32x2")], none), "trqam");
        assert_eq!(label_of("sac", &[("observation", "errors")], none), "sac");
        assert_eq!(
            label_of("sac", &[("observation", "raw")], none),
            "sac obs=raw"
        );
        assert_eq!(
            label_of("td3", &[("preset", "report")], Randomization::Report),
            "td3-report [report]"
        );
    }

    #[test]
    fn checkpoint_steps_are_parsed() {
        assert_eq!(checkpoint_step(Path::new("a/step-000000020")), Some(20));
        assert_eq!(checkpoint_step(Path::new("a/.tmp-step-1")), None);
    }
}
