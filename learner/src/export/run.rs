//! A run's checkpoint as an ONNX file, with the metadata that says what it is: what
//! `gyro-server export` writes and the learner service serves (`gyroctl runs export`).
//!
//! [`onnx_for_run`] exports the checkpoint of a run directory that [`Which`] names (the best
//! evaluation's, or the latest), [`onnx_for_algorithm`] any loaded algorithm. Before anything is
//! returned the description is checked against the native policy on the embedded test vectors
//! ([`ExportedPolicy::evaluate`]); a description that does not compute the policy is an error,
//! not a file.
//!
//! # Metadata (`metadata_props`)
//! | key | value |
//! |---|---|
//! | `gyro.format` | `1`: the version of this layout |
//! | `gyro.algorithm` | the registry name (`trqam`, `td3`, …) |
//! | `gyro.algo_config` | the algorithm's recorded configuration (JSON) |
//! | `gyro.run_spec` | the run spec the run was started from (JSON; `null` for older runs) |
//! | `gyro.updates` | the checkpoint's update count (also the model's `model_version`) |
//! | `gyro.checkpoint` | `best`, or the checkpoint's directory name (`step-000020000`) |
//! | `gyro.evaluation` | the evaluation protocol's results for this checkpoint (JSON, see [`evaluation_of`]), `null` when none was recorded |
//! | `gyro.policy` | one line: the computation and the network |
//! | `gyro.observation` | the input's layout and the feature encoding done inside the graph |
//! | `gyro.observation_features` | `raw`, `errors` or `fine-errors` |
//! | `gyro.action` | the output's layout: normalized voltages, volts = 10·action |
//! | `gyro.noise` | the `noise` input's meaning and default (absent for policies without one) |
//! | `gyro.test_vectors` | JSON `{observations, actions[, noise, actions_with_noise], tolerance}`: native actions of the policy, so any runtime can check the file |

use std::path::Path;

use gyro_sim::{ACT_DIM, OBS_DIM};
use serde::Serialize;
use serde_json::{json, Value};

use super::onnx::{to_onnx, NoiseInput, NOISE_INPUT, OPSET};
use super::{sample_noise, sample_observations, ExportedPolicy, PolicyGraph};
use crate::algo::Algorithm;
use crate::error::{invalid, Result};
use crate::rng::seeded;
use crate::run::checkpoints::{self, Selected, Which};
use crate::run::{read_metrics, read_run_file};

/// The seed of the embedded test vectors' observations (and noise).
const TEST_VECTOR_SEED: u64 = 0x0_0E55_0001;
/// The deviation from the native policy the file's readers are promised (and tests hold
/// tract and onnxruntime to).
pub const TOLERANCE: f64 = 1e-5;
/// The deviation of the description itself above which the exporter refuses: f32 rounding of
/// a healthy network stays near 1e-6; far beyond the promise, the description is not the policy.
const REFUSE_ABOVE: f64 = 1e-4;

/// The most test vectors a file embeds (they are JSON text in the metadata).
pub const MAX_TEST_VECTORS: usize = 1024;

/// How to export.
#[derive(Clone, Debug, PartialEq)]
pub struct ExportOptions {
    /// How the `noise` input of flow policies and FQL is declared.
    pub noise: NoiseInput,
    /// Observations in the embedded test vectors (at least 1).
    pub test_vectors: usize,
}

impl Default for ExportOptions {
    fn default() -> Self {
        ExportOptions {
            noise: NoiseInput::Optional,
            test_vectors: 16,
        }
    }
}

/// What the metadata records of a policy's origin.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ExportInfo {
    pub algorithm: String,
    pub algo_config: Value,
    pub run_spec: Option<Value>,
    pub updates: u64,
    /// The checkpoint's directory name.
    pub checkpoint: String,
    pub evaluation: Option<Value>,
}

/// An exported policy: the file's bytes and what a caller prints about them.
#[derive(Clone, Debug, Serialize)]
pub struct OnnxExport {
    #[serde(skip)]
    pub bytes: Vec<u8>,
    pub size: usize,
    pub algorithm: String,
    pub updates: u64,
    pub checkpoint: String,
    pub observation: String,
    pub policy: String,
    pub opset: i64,
    /// How the `noise` input is declared; `None` for policies without one.
    pub noise_input: Option<NoiseInput>,
    pub test_vectors: usize,
    /// max |Δaction| between the native policy and the description on the test vectors.
    pub max_test_deviation: f64,
}

/// The checkpoint `which` names (see [`crate::run::checkpoints`]: the best evaluation's, or the
/// latest) of the run in `run_dir`, as ONNX. What `gyro-server export` and the learner service
/// call.
pub fn onnx_for_run(run_dir: &Path, which: Which, options: &ExportOptions) -> Result<OnnxExport> {
    // A directory that is no run says so (rather than "no checkpoint yet").
    read_run_file(run_dir)?;
    let (mut algo, run, selected) = checkpoints::load(run_dir, which)?;
    let info = ExportInfo {
        algorithm: run.algo.clone(),
        algo_config: run.algo_config.clone(),
        run_spec: run.spec.as_ref().and_then(|s| serde_json::to_value(s).ok()),
        updates: selected.updates,
        checkpoint: checkpoint_name(&selected),
        evaluation: evaluation_of(run_dir, &selected),
    };
    onnx_for_algorithm(algo.as_mut(), &info, options)
}

/// `best` or the `step-N` directory's name.
fn checkpoint_name(selected: &Selected) -> String {
    match selected.which {
        Which::Best => Which::Best.as_str().to_string(),
        Which::Latest => selected
            .path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
    }
}

/// The evaluation protocol's results for a selected checkpoint, as far as the run recorded
/// them: `{"checkpoint", "updates", "report", "metrics"}` — the report that made `best/` best
/// or the final one of the run's final checkpoint (`null` otherwise), and the `eval/…` metric
/// events at the checkpoint's update count. `None` when neither exists.
pub fn evaluation_of(run_dir: &Path, selected: &Selected) -> Option<Value> {
    let metrics: serde_json::Map<String, Value> = read_metrics(&run_dir.join("metrics.jsonl"))
        .unwrap_or_default()
        .into_iter()
        .filter(|e| e.step == selected.updates && e.key.starts_with("eval/"))
        .map(|e| (e.key, json!(e.value)))
        .collect();
    if metrics.is_empty() && selected.report.is_none() {
        return None;
    }
    Some(json!({
        "checkpoint": selected.which.as_str(),
        "updates": selected.updates,
        "report": selected.report,
        "metrics": metrics,
    }))
}

/// Rows that probe the encoding's edge cases: on the reference, and errors across the ±π seam.
fn edge_observations() -> Vec<f32> {
    let pi = std::f64::consts::PI;
    let row = |theta: f64, phi: f64, theta_ref: f64, phi_ref: f64| {
        [
            theta.cos(),
            theta.sin(),
            0.0,
            phi.cos(),
            phi.sin(),
            0.0,
            theta_ref / pi,
            phi_ref / pi,
            0.5,
        ]
        .map(|v| v as f32)
    };
    [
        row(0.0, 0.0, 0.0, 0.0),
        row(pi - 0.01, -(pi - 0.02), -(pi - 0.01), pi - 0.02),
    ]
    .concat()
}

fn actions_of(
    algo: &mut dyn Algorithm,
    observations: &[f32],
    noise: Option<&[f32]>,
) -> Result<Vec<f32>> {
    let mut actions = vec![0.0f32; observations.len() / OBS_DIM * ACT_DIM];
    match noise {
        Some(z) => algo.act_from_noise(observations, z, &mut actions)?,
        None => algo.act(observations, &mut actions, &mut seeded(0), false)?,
    }
    Ok(actions)
}

fn max_deviation(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (*x as f64 - *y as f64).abs())
        .fold(0.0, f64::max)
}

fn rows(values: &[f32], width: usize) -> Value {
    Value::from(
        values
            .chunks_exact(width)
            .map(|r| Value::from(r.to_vec()))
            .collect::<Vec<_>>(),
    )
}

/// A loaded algorithm's deterministic policy as ONNX, with `info` in the metadata.
pub fn onnx_for_algorithm(
    algo: &mut dyn Algorithm,
    info: &ExportInfo,
    options: &ExportOptions,
) -> Result<OnnxExport> {
    if !(1..=MAX_TEST_VECTORS).contains(&options.test_vectors) {
        return Err(invalid(format!(
            "{} test vectors: an export embeds 1 to {MAX_TEST_VECTORS}",
            options.test_vectors
        )));
    }
    let policy: ExportedPolicy = algo.exported_policy()?;
    policy.validate()?;
    let mut observations = edge_observations();
    let mut rng = seeded(TEST_VECTOR_SEED);
    let random = options
        .test_vectors
        .saturating_sub(observations.len() / OBS_DIM);
    observations.extend(sample_observations(&mut rng, random));
    observations.truncate(options.test_vectors * OBS_DIM);
    let n = observations.len() / OBS_DIM;
    let native = actions_of(algo, &observations, None)?;
    let mut deviation = max_deviation(&native, &policy.evaluate(&observations, None)?);
    let mut vectors = json!({
        "observations": rows(&observations, OBS_DIM),
        "actions": rows(&native, ACT_DIM),
        "tolerance": TOLERANCE,
    });
    let noise_dim = policy.graph.noise_dim();
    if let Some(d) = noise_dim {
        let noise = sample_noise(&mut rng, n * d);
        let with_noise = actions_of(algo, &observations, Some(&noise))?;
        deviation = deviation.max(max_deviation(
            &with_noise,
            &policy.evaluate(&observations, Some(&noise))?,
        ));
        vectors["noise"] = rows(&noise, d);
        vectors["actions_with_noise"] = rows(&with_noise, ACT_DIM);
    }
    if deviation.is_nan() || deviation > REFUSE_ABOVE {
        return Err(invalid(format!(
            "the exported description of {} deviates from its policy by {deviation:e} on the test vectors: not exported (a bug of its `exported_policy`)",
            info.algorithm
        )));
    }
    let observation = policy.observation;
    let encoding = match observation {
        crate::features::Observation::Raw => "none: the networks see the observation as it is",
        crate::features::Observation::Errors => {
            "`errors`, computed inside the graph: columns 0, 1 become cos/sin of e_θ = θ − π·o₆, columns 6, 7 cos/sin of e_φ = φ − π·o₇ (in double precision, then float)"
        }
        crate::features::Observation::FineErrors => {
            "`fine-errors`, computed inside the graph: columns 0, 1 become cos e_θ and g(sin e_θ) for e_θ = θ − π·o₆, columns 6, 7 cos e_φ and g(sin e_φ) for e_φ = φ − π·o₇, with g(s) = (s + tanh(s / 0.01)) / 2 (errors in double precision, then float)"
        }
    };
    let noise_text = noise_dim.map(|_| {
        let what = match policy.graph {
            PolicyGraph::EulerFlow { steps, .. } => format!(
                "x₀, the start of the flow's {steps} Euler steps (N(0, I) to sample the stochastic policy)"
            ),
            _ => "z, the one-step policy's latent input (N(0, I) to sample the stochastic policy)".to_string(),
        };
        let default = match options.noise {
            NoiseInput::Optional => format!(
                "optional: `{NOISE_INPUT}` has a [1, 2] zero initializer, broadcast to [N, 2] — the deterministic policy when not fed; runtimes that treat inputs with initializers as constants (tract) always use 0"
            ),
            NoiseInput::Required => "required: feed zeros for the deterministic policy".to_string(),
        };
        format!("{NOISE_INPUT}[N, 2] = {what}; {default}")
    });
    let text = |v: &Option<Value>| v.as_ref().map_or("null".to_string(), Value::to_string);
    let mut metadata: Vec<(String, String)> = vec![
        ("gyro.format".into(), "1".into()),
        ("gyro.algorithm".into(), info.algorithm.clone()),
        ("gyro.algo_config".into(), info.algo_config.to_string()),
        ("gyro.run_spec".into(), text(&info.run_spec)),
        ("gyro.updates".into(), info.updates.to_string()),
        ("gyro.checkpoint".into(), info.checkpoint.clone()),
        ("gyro.evaluation".into(), text(&info.evaluation)),
        ("gyro.policy".into(), policy.graph.describe()),
        (
            "gyro.observation".into(),
            format!(
                "observation[N, 9] = [cos θ, sin θ, θ̇/10.472, cos φ, sin φ, φ̇/10.472, θ_ref/π, φ_ref/π, ω/31.416], the simulator's observation (rad/s: 10.472 = 100 RPM, 31.416 = 300 RPM); feature encoding: {encoding}"
            ),
        ),
        ("gyro.observation_features".into(), observation.name().into()),
        (
            "gyro.action".into(),
            "action[N, 2] = (u_θ, u_φ)/10 in [−1, 1]: the motors' voltages are 10·action V".into(),
        ),
    ];
    if let Some(t) = noise_text {
        metadata.push(("gyro.noise".into(), t));
    }
    metadata.push(("gyro.test_vectors".into(), vectors.to_string()));
    let doc = format!(
        "gyro {} policy after {} updates ({}): {}. Deterministic policy of the evaluation protocol; see metadata_props `gyro.*`.",
        info.algorithm,
        info.updates,
        info.checkpoint,
        policy.graph.describe()
    );
    let model_version = i64::try_from(info.updates).unwrap_or(i64::MAX);
    let bytes = to_onnx(&policy, options.noise, &metadata, model_version, &doc)?;
    Ok(OnnxExport {
        size: bytes.len(),
        bytes,
        algorithm: info.algorithm.clone(),
        updates: info.updates,
        checkpoint: info.checkpoint.clone(),
        observation: observation.name().into(),
        policy: policy.graph.describe(),
        opset: OPSET,
        noise_input: noise_dim.map(|_| options.noise),
        test_vectors: n,
        max_test_deviation: deviation,
    })
}
