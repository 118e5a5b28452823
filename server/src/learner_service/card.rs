//! What the dashboard's controller card shows of a trained run, and ExportPolicy:
//!
//! - [`Manager::controller`]: the run's checkpoints (best and latest, with their evaluations)
//!   and its latest evaluation's `eval/…` metrics;
//! - [`Manager::rollout`]: a named scenario (`step` for the card's step response) driven by the
//!   run's served policy, through the policy cache ([`super::serving`]), so it is exactly the
//!   policy Act answers with;
//! - [`Manager::baselines`]: the classical controllers (`gyro_sim::classical`: fl, pid, fl-i) on
//!   the evaluation protocol of the run's environment (or a randomization preset), computed once
//!   per environment and kept;
//! - [`Manager::export_policy`]: a checkpoint's policy as ONNX
//!   ([`gyro_learner::export::onnx_for_run`]), with its metadata.

use std::sync::Arc;

use gyro_learner::export::{onnx, onnx_for_run, ExportOptions};
use gyro_learner::run::checkpoints::{self, Which};
use gyro_learner::run::read_run_file;
use gyro_learner::LearnerError;
use gyro_sim::eval::{EvalOptions, Trajectory, DEFAULT_EVAL_SEED};
use gyro_sim::{EnvConfig, Randomization, Scenario};
use serde::Serialize;
use serde_json::{json, Value};

use super::error::ApiError;
use super::manager::{lock, Manager};
use super::serving::{checkpoint_error, parse_checkpoint};

/// Most trials a baselines request may ask for.
pub const MAX_BASELINE_TRIALS: usize = 1000;

/// An exported policy file and what it was made from.
#[derive(Debug, Clone)]
pub struct ExportedFile {
    pub bytes: Vec<u8>,
    pub format: &'static str,
    /// `best` or `latest`.
    pub checkpoint: &'static str,
    pub updates: u64,
    pub algo: String,
    /// The file's metadata (`gyro.…` keys; JSON values nested), as a JSON object.
    pub metadata: Value,
    /// `RUNID-ALGO-UPDATES.onnx`.
    pub file_name: String,
}

/// A scenario episode of a run's served policy.
#[derive(Debug, Clone, Serialize)]
pub struct Rollout {
    pub run_id: String,
    pub scenario: String,
    pub checkpoint: &'static str,
    pub updates: u64,
    pub success_rate: Option<f64>,
    pub trajectory: Trajectory,
}

/// An export failure after the checkpoint was found: the algorithm cannot be described as a
/// file (a precondition of the run), or a damaged file / a bug (internal).
fn export_error(id: &str, e: LearnerError) -> ApiError {
    match e {
        LearnerError::Invalid(m) => ApiError::Conflict(format!("run {id} cannot be exported: {m}")),
        other => ApiError::internal(format!("run {id}: export failed: {other}")),
    }
}

/// The file's `metadata_props` as one JSON object; values that are JSON objects, arrays or
/// null are nested, the rest kept as the strings they are.
fn metadata_object(props: Vec<(String, String)>) -> Value {
    let map: serde_json::Map<String, Value> = props
        .into_iter()
        .map(|(k, v)| {
            let nested = serde_json::from_str::<Value>(&v)
                .ok()
                .filter(|j| j.is_object() || j.is_array() || j.is_null());
            (k, nested.unwrap_or(Value::String(v)))
        })
        .collect();
    Value::Object(map)
}

impl Manager {
    /// ExportPolicy: checkpoint `checkpoint` (`""`/best, latest) of run `id` as `format` (`""`
    /// or onnx). Blocking (loads the checkpoint, builds and checks the graph).
    pub fn export_policy(
        &self,
        id: &str,
        checkpoint: &str,
        format: &str,
    ) -> Result<ExportedFile, ApiError> {
        let which = parse_checkpoint(checkpoint)?;
        match format.trim() {
            "" | "onnx" => {}
            other => {
                return Err(ApiError::Invalid(format!(
                    "unknown export format `{other}` (known: onnx)"
                )))
            }
        }
        self.row(id)?;
        let dir = self.run_dir(id);
        // The checkpoint's own errors first, each with its answer (no checkpoint yet: 409).
        checkpoints::select(&dir, which).map_err(|e| checkpoint_error(id, e))?;
        let export = onnx_for_run(&dir, which, &ExportOptions::default())
            .map_err(|e| export_error(id, e))?;
        let metadata = onnx::read_metadata(&export.bytes)
            .map(metadata_object)
            .map_err(|e| ApiError::internal(format!("run {id}: the exported file: {e}")))?;
        let checkpoint = if export.checkpoint == Which::Best.as_str() {
            Which::Best.as_str()
        } else {
            Which::Latest.as_str()
        };
        Ok(ExportedFile {
            file_name: format!("{id}-{}-{}.onnx", export.algorithm, export.updates),
            format: "onnx",
            checkpoint,
            updates: export.updates,
            algo: export.algorithm.clone(),
            metadata,
            bytes: export.bytes,
        })
    }

    /// The controller card's facts: both checkpoints (or null) with their evaluations, and the
    /// run's newest `eval/…` events (one evaluation's). Blocking.
    pub fn controller(&self, id: &str) -> Result<Value, ApiError> {
        self.row(id)?;
        let dir = self.run_dir(id);
        let describe = |which: Which| -> Result<Value, ApiError> {
            match checkpoints::select(&dir, which) {
                // A request for best answered by the latest is no best checkpoint.
                Ok(s) if s.which != which => Ok(Value::Null),
                Ok(s) => Ok(json!({
                    "checkpoint": s.which.as_str(),
                    "updates": s.updates,
                    "success_rate": s.report.as_ref().map(|r| r.success_rate),
                    "report": s.report,
                })),
                Err(checkpoints::CheckpointError::NoCheckpoint { .. }) => Ok(Value::Null),
                Err(e) => Err(checkpoint_error(id, e)),
            }
        };
        let (best, latest) = (describe(Which::Best)?, describe(Which::Latest)?);
        let events = self.store.latest_eval(id).map_err(ApiError::internal)?;
        let evaluation = events.first().map(|first| {
            let metrics: serde_json::Map<String, Value> = events
                .iter()
                .map(|e| (e.key.clone(), json!(e.value)))
                .collect();
            json!({"step": first.step, "metrics": metrics})
        });
        Ok(json!({
            "run_id": id,
            "best": best,
            "latest": latest,
            "latest_evaluation": evaluation,
        }))
    }

    /// Scenario `scenario` driven by checkpoint `checkpoint` of run `id`, through the policy
    /// cache.
    pub async fn rollout(
        self: &Arc<Self>,
        id: &str,
        scenario: &str,
        checkpoint: &str,
    ) -> Result<Rollout, ApiError> {
        let which = parse_checkpoint(checkpoint)?;
        let scenario =
            Scenario::by_name(scenario.trim()).map_err(|e| ApiError::Invalid(e.to_string()))?;
        let selection = self.serving.selection(self, id, which).await?;
        let handle = self.serving.worker(id, &selection).await?;
        let label = format!(
            "{id} {}@{}",
            selection.selected.which, selection.selected.updates
        );
        let mut policy = handle.blocking_policy(label);
        let name = scenario.name.to_string();
        let trajectory = tokio::task::spawn_blocking(move || scenario.rollout(&mut policy, |_| {}))
            .await
            .map_err(ApiError::from_join)?
            .map_err(|e| ApiError::internal(format!("run {id}: the {name} rollout: {e}")))?;
        Ok(Rollout {
            run_id: id.to_string(),
            scenario: name,
            checkpoint: selection.selected.which.as_str(),
            updates: selection.selected.updates,
            success_rate: selection.success_rate(),
            trajectory,
        })
    }

    /// The classical baselines on the evaluation protocol (the run's evaluations' seed, bound
    /// and threads) of run `run`'s environment, else of the nominal model with `randomization`,
    /// with `trials` trials. Blocking (evaluates when this environment was not asked before).
    pub fn baselines(
        &self,
        run: Option<&str>,
        randomization: Option<&str>,
        trials: usize,
    ) -> Result<Value, ApiError> {
        if !(1..=MAX_BASELINE_TRIALS).contains(&trials) {
            return Err(ApiError::Invalid(format!(
                "trials must be in 1..={MAX_BASELINE_TRIALS}"
            )));
        }
        let env = match (run, randomization) {
            (Some(_), Some(_)) => {
                return Err(ApiError::Invalid(
                    "give run or randomization, not both (a run has its own environment)".into(),
                ))
            }
            (Some(id), None) => {
                self.row(id)?;
                read_run_file(&self.run_dir(id))
                    .map_err(|_| {
                        ApiError::Conflict(format!(
                            "run {id} has not started yet: its environment is not recorded"
                        ))
                    })?
                    .train
                    .env
            }
            (None, preset) => EnvConfig {
                randomization: match preset.map(str::trim).filter(|p| !p.is_empty()) {
                    Some(p) => p
                        .parse::<Randomization>()
                        .map_err(|e| ApiError::Invalid(e.to_string()))?,
                    None => Randomization::None,
                },
                ..EnvConfig::default()
            },
        };
        let key = format!(
            "{}|{trials}",
            serde_json::to_string(&env).map_err(ApiError::internal)?
        );
        if let Some(v) = lock(&self.baselines).get(&key) {
            return Ok(v.clone());
        }
        let options = EvalOptions::default();
        let reports =
            gyro_sim::classical::evaluate_all(&env, trials, DEFAULT_EVAL_SEED, options.threads)
                .map_err(|e| ApiError::Invalid(format!("the baselines' environment: {e}")))?;
        let describe = |name: &str| {
            gyro_sim::classical::CLASSICAL
                .iter()
                .find(|(n, _)| *n == name)
                .map(|(_, d)| *d)
                .unwrap_or_default()
        };
        let value = json!({
            "randomization": env.randomization.name(),
            "run_id": run,
            "trials": trials,
            "seed": DEFAULT_EVAL_SEED,
            "baselines": reports.iter().map(|r| json!({
                "controller": r.controller,
                "description": describe(r.controller),
                "report": r.report,
            })).collect::<Vec<_>>(),
        });
        lock(&self.baselines).insert(key, value.clone());
        Ok(value)
    }
}
