//! The comparison of runs — per method (algorithm and the settings that make a variant: the
//! run's label), mean ± std over seeds of the protocol metrics beside the report's Table 17 / 19
//! columns and FL, learning curves against updates and environment steps, and the KL-tracking
//! traces — computed once here for `gyro-server compare`, the learner service's sweeps
//! (`GET /api/sweeps/{id}`, gRPC GetSweep, `gyroctl sweeps show`) and the dashboard's sweep page.
//! Every number is formatted here too ([`Comparison::markdown`], [`Row::cells`]), so every client
//! prints the same digits.
//!
//! Runs still training count in their method (`n`) but have no report yet: a cell then says how
//! many of the method's runs it averages (`0.95 ± 0.02 (2/3)`); curves use what has been measured.
//!
//! Beside the learned methods and the report's reference columns stand **measured classical
//! baselines** ([`Comparison::classical`], [`Row::classical`]): every controller of
//! [`gyro_sim::classical`] (fl, pid, fl-i) evaluated on the runs' own protocol — the environment
//! their final evaluation used, its trial count, the evaluation seed — one set per distinct
//! protocol. A protocol comes from a run's spec ([`Protocol::of_spec`]) or, exactly, from its
//! recorded loop configuration ([`Protocol::of_train`], what `gyro-server compare` passes). The
//! evaluations are deterministic, so each protocol's are computed once per process and cached
//! ([`classical_reports`]): a sweep's page that is read every few seconds does not re-run them.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};

use gyro_sim::classical::{self, ClassicalReport};
use gyro_sim::eval::DEFAULT_EVAL_SEED;
use gyro_sim::{EnvConfig, EvalReport};
use serde::Serialize;

use crate::run::{DataChoice, RunSpec};
use crate::train::{MetricEvent, TrainConfig};

/// The metric keys a comparison reads (a service can fetch only these).
pub const KEYS: [&str; 6] = [
    "eval/success_rate",
    "eval/env_steps",
    "eval/theta_mae",
    "eval/phi_mae",
    "trqam/kl_ema",
    "trqam/kl_budget",
];

/// One run, as a comparison sees it.
#[derive(Clone, Debug)]
pub struct RunResult {
    /// Its name (a run id, or a directory).
    pub id: String,
    /// Its method (`RunFile::label`, `Plan::label`): seeds of one method share it.
    pub label: String,
    /// Its spec, when known: runs that share a label but differ in a setting, their dataset or
    /// their environment are told apart by what differs (`trqam · hidden=256x2`).
    pub spec: Option<RunSpec>,
    /// The final evaluation; `None` while it trains (or when it failed).
    pub report: Option<EvalReport>,
    /// Its metric events (at least those of [`KEYS`]).
    pub events: Vec<MetricEvent>,
}

/// Mean and (population) standard deviation of `values`.
pub fn mean_std(values: &[f64]) -> (f64, f64) {
    let n = values.len().max(1) as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
    (mean, var.sqrt())
}

/// Mean ± std over the runs that have the value, out of `of`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Stat {
    pub mean: Option<f64>,
    pub std: Option<f64>,
    /// Runs that have the value.
    pub n: usize,
    /// Runs of the method.
    pub of: usize,
}

impl Stat {
    fn of(values: &[Option<f64>], scale: f64) -> Stat {
        let present: Vec<f64> = values.iter().flatten().map(|v| v * scale).collect();
        let (mean, std) = if present.is_empty() {
            (None, None)
        } else {
            let (m, s) = mean_std(&present);
            (Some(m), Some(s))
        };
        Stat {
            mean,
            std,
            n: present.len(),
            of: values.len(),
        }
    }

    fn cell(&self, digits: usize) -> String {
        match (self.mean, self.std) {
            (Some(m), Some(s)) if self.n < self.of => {
                format!("{m:.digits$} ± {s:.digits$} ({}/{})", self.n, self.of)
            }
            (Some(m), Some(s)) => format!("{m:.digits$} ± {s:.digits$}"),
            _ => "—".into(),
        }
    }
}

/// A method: the runs that share a label.
#[derive(Clone, Debug, Serialize)]
pub struct Method {
    pub label: String,
    pub runs: Vec<String>,
    /// Runs with a final report.
    pub reported: usize,
}

/// One row of the table: a metric, per method its θ (and φ) statistics and the printed cell.
#[derive(Clone, Debug, Serialize)]
pub struct Row {
    pub metric: &'static str,
    /// Per method: θ (or the metric itself) and φ (absent for one-number metrics).
    pub values: Vec<(Stat, Option<Stat>)>,
    /// Per method, as printed: `m ± s` or `θ / φ`.
    pub cells: Vec<String>,
    /// Per measured classical baseline ([`Comparison::classical`], same order), as printed.
    pub classical: Vec<String>,
    /// The report's TD3 (Table 17), FL (Table 17) and robust TD3 under randomization (Table 19).
    pub reference: [&'static str; 3],
}

/// What a run's final evaluation was: the protocol its classical baselines are measured on.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Protocol {
    pub env: EnvConfig,
    pub trials: usize,
    pub seed: u64,
}

impl Protocol {
    /// The protocol of evaluating on `env`. The evaluation measures errors and voltages, never
    /// the reward (spec/gyroscope.md §8), so runs that differ only in their training reward share
    /// one protocol and one set of classical columns: the reward is set to its default here.
    fn new(env: &EnvConfig, trials: usize, seed: u64) -> Protocol {
        Protocol {
            env: EnvConfig {
                reward: Default::default(),
                ..env.clone()
            },
            trials,
            seed,
        }
    }

    /// Exactly what a run recorded (`run.json`'s `train`): its environment and final trial count,
    /// on the evaluation seed every run's evaluations use.
    pub fn of_train(train: &TrainConfig) -> Protocol {
        Protocol::new(&train.env, train.final_eval_trials, DEFAULT_EVAL_SEED)
    }

    /// What a run's spec plans, as the run resolves it: the dataset's environment (a preset's,
    /// a file's recorded `env_config`, or the nominal model without a dataset) with the spec's
    /// overrides, and the planned final trial count. Dataset files are named as paths here (the
    /// service's names under its datasets folder need [`Protocol::of_train`]).
    pub fn of_spec(spec: &RunSpec) -> Result<Protocol, String> {
        let plan = crate::run::plan(spec, &|name| Ok(PathBuf::from(name)))?;
        let base = match &plan.data {
            DataChoice::None => EnvConfig::default(),
            DataChoice::Preset(preset) => preset.env.clone(),
            DataChoice::File(path) => dataset_env(path)?,
        };
        Ok(Protocol::new(
            &plan.env_for(&base)?,
            plan.train.final_eval_trials,
            DEFAULT_EVAL_SEED,
        ))
    }

    /// The protocol of a run: from its spec, with the trial count its final report states when
    /// it has one.
    fn of_run(run: &RunResult) -> Result<Protocol, String> {
        let spec = run.spec.as_ref().ok_or("no spec recorded")?;
        let mut protocol = Protocol::of_spec(spec)?;
        if let Some(report) = &run.report {
            protocol.trials = report.trials;
        }
        Ok(protocol)
    }
}

/// Largest safetensors header read for a dataset's environment.
const MAX_HEADER_BYTES: u64 = 16 << 20;

/// The `env_config` a dataset file records, read from its safetensors header alone (8 bytes of
/// little-endian length, then the JSON header with `__metadata__`), not its columns.
fn dataset_env(path: &Path) -> Result<EnvConfig, String> {
    use std::io::Read;
    let what = |e: String| format!("dataset {}: {e}", path.display());
    let mut file = std::fs::File::open(path).map_err(|e| what(e.to_string()))?;
    let mut len = [0u8; 8];
    file.read_exact(&mut len).map_err(|e| what(e.to_string()))?;
    let len = u64::from_le_bytes(len);
    if len > MAX_HEADER_BYTES {
        return Err(what(format!("header of {len} bytes is not plausible")));
    }
    let mut header = vec![0u8; len as usize];
    file.read_exact(&mut header)
        .map_err(|e| what(e.to_string()))?;
    let header: serde_json::Value =
        serde_json::from_slice(&header).map_err(|e| what(format!("header: {e}")))?;
    let env = header["__metadata__"]["env_config"]
        .as_str()
        .ok_or_else(|| what("no env_config in its metadata".into()))?;
    serde_json::from_str(env).map_err(|e| what(format!("env_config: {e}")))
}

/// The measured classical baselines of one protocol, computed once per process: the same
/// protocol always gives the same reports (seeded, deterministic), so a cache is exact.
/// Bounded: beyond 64 protocols it starts over.
pub fn classical_reports(protocol: &Protocol) -> Result<Arc<Vec<ClassicalReport>>, String> {
    static CACHE: OnceLock<Mutex<HashMap<String, Arc<Vec<ClassicalReport>>>>> = OnceLock::new();
    let key = serde_json::to_string(protocol).map_err(|e| e.to_string())?;
    let cache = CACHE.get_or_init(Default::default);
    if let Some(hit) = cache.lock().unwrap_or_else(|e| e.into_inner()).get(&key) {
        return Ok(hit.clone());
    }
    // Evaluated outside the lock: readers of other protocols do not wait on this one.
    let reports = Arc::new(
        classical::evaluate_all(&protocol.env, protocol.trials, protocol.seed, 1)
            .map_err(|e| e.to_string())?,
    );
    let mut map = cache.lock().unwrap_or_else(|e| e.into_inner());
    if map.len() >= 64 {
        map.clear();
    }
    map.insert(key, reports.clone());
    Ok(reports)
}

/// One measured classical baseline: a controller of [`gyro_sim::classical`] on one protocol.
#[derive(Clone, Debug, Serialize)]
pub struct ClassicalBaseline {
    /// As the table heads it: `pid (classical)`, and with several protocols what tells them
    /// apart (`pid (classical) · randomization=report`).
    pub label: String,
    pub controller: &'static str,
    pub protocol: Protocol,
    pub report: EvalReport,
}

/// The reference columns' headings, in [`Row::reference`]'s order.
pub const REFERENCE_COLUMNS: [&str; 3] = [
    "TD3 (report T17)",
    "FL (report T17)",
    "robust TD3, randomized (report T19)",
];

/// A mean ± std curve of one method: at each x, over the runs measured there.
#[derive(Clone, Debug, Serialize)]
pub struct Band {
    pub label: String,
    pub points: Vec<BandPoint>,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct BandPoint {
    pub x: f64,
    pub mean: f64,
    pub std: f64,
    /// Runs measured at `x`.
    pub n: usize,
}

/// One run's KL EMA against updates.
#[derive(Clone, Debug, Serialize)]
pub struct KlTrace {
    pub run: String,
    pub label: String,
    pub points: Vec<(f64, f64)>,
    /// Mean D̄ over the second half of the trace, and relative to ε in %.
    pub second_half_mean: f64,
    pub relative_percent: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct KlTracking {
    pub budget: f64,
    pub traces: Vec<KlTrace>,
}

/// Everything a comparison shows.
#[derive(Clone, Debug, Serialize)]
pub struct Comparison {
    pub methods: Vec<Method>,
    pub reference_columns: [&'static str; 3],
    pub rows: Vec<Row>,
    /// Mean success rate against updates.
    pub success_by_updates: Vec<Band>,
    /// Against environment steps (online evaluations only; methods with fewer than two points
    /// are left out).
    pub success_by_env_steps: Vec<Band>,
    /// The mean of θ's and φ's MAE, against environment steps.
    pub mae_by_env_steps: Vec<Band>,
    pub kl: Option<KlTracking>,
    /// Measured classical baselines on the runs' protocols (module doc), one set per protocol.
    pub classical: Vec<ClassicalBaseline>,
    /// Runs whose protocol is unknown, so that no baseline stands for them: `id: why`.
    pub classical_missing: Vec<String>,
    /// The table and the per-evaluation tables, as `gyro-server compare` prints them.
    pub markdown: String,
}

/// What a learning curve is plotted against.
#[derive(Clone, Copy, PartialEq)]
enum Axis {
    Updates,
    EnvSteps,
}

/// Per method, mean ± std over its runs of the (per run: mean of the keys `pick` accepts)
/// evaluation values, against `axis`.
fn bands(
    methods: &[Method],
    runs: &BTreeMap<&str, &RunResult>,
    pick: impl Fn(&str) -> bool,
    axis: Axis,
) -> Vec<Band> {
    let mut out = Vec::new();
    for m in methods {
        let mut by_x: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
        for id in &m.runs {
            let r = runs[id.as_str()];
            let env_steps_at: BTreeMap<u64, f64> = r
                .events
                .iter()
                .filter(|e| e.key == "eval/env_steps")
                .map(|e| (e.step, e.value))
                .collect();
            let mut this_run: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
            for e in r.events.iter().filter(|e| pick(&e.key)) {
                let x = match axis {
                    Axis::Updates => Some(e.step),
                    Axis::EnvSteps => env_steps_at.get(&e.step).map(|&v| v as u64),
                };
                if let Some(x) = x {
                    this_run.entry(x).or_default().push(e.value);
                }
            }
            for (x, values) in this_run {
                by_x.entry(x).or_default().push(mean_std(&values).0);
            }
        }
        let points: Vec<BandPoint> = by_x
            .iter()
            .filter(|(x, _)| axis == Axis::Updates || **x > 0)
            .map(|(x, v)| {
                let (mean, std) = mean_std(v);
                BandPoint {
                    x: *x as f64,
                    mean,
                    std,
                    n: v.len(),
                }
            })
            .collect();
        if axis == Axis::Updates || points.len() > 1 {
            out.push(Band {
                label: m.label.clone(),
                points,
            });
        }
    }
    out
}

type Pick = fn(&EvalReport) -> (Option<f64>, Option<f64>);

/// (row, values, digits, scale, report T17 TD3, report T17 FL, report T19 robust TD3)
const ROWS: [(&str, Pick, usize, f64, [&str; 3]); 9] = [
    (
        "success rate [%]",
        |r| (Some(r.success_rate), None),
        1,
        100.0,
        ["—", "—", "—"],
    ),
    (
        "MAE [rad]",
        |r| (Some(r.theta.mae), Some(r.phi.mae)),
        3,
        1.0,
        ["0.16 / 0.11", "0.2434 / 0.2931", "0.16 / 0.09"],
    ),
    (
        "MSSE [rad]",
        |r| (r.theta.msse, r.phi.msse),
        4,
        1.0,
        ["0.0060 / 0.0134", "0 / 0", "0.0071 / 0.0131"],
    ),
    (
        "in bounds [%]",
        |r| (Some(r.theta.in_bounds), Some(r.phi.in_bounds)),
        1,
        100.0,
        ["100 / 100", "100 / 100", "100 / 99.5"],
    ),
    (
        "rise time [s]",
        |r| (r.theta.rise_time, r.phi.rise_time),
        2,
        1.0,
        ["0.59 / 0.45", "1.03 / 0.99", "—"],
    ),
    (
        "settling time [s]",
        |r| (r.theta.settling_time, r.phi.settling_time),
        2,
        1.0,
        ["0.79 / 0.73", "1.79 / 1.90", "—"],
    ),
    (
        "control magnitude [V]",
        |r| (Some(r.theta.u_mean), Some(r.phi.u_mean)),
        2,
        1.0,
        ["0.86 / 0.49", "1.32 / 1.05", "0.955 / 0.735"],
    ),
    (
        "control variation per sample [V]",
        |r| {
            let finite = |v: f64| v.is_finite().then_some(v);
            (
                finite(r.theta.u_variation_per_sample),
                finite(r.phi.u_variation_per_sample),
            )
        },
        3,
        1.0,
        ["0.08 / 0.07", "0.12 / 0.07", "0.14 / 0.11"],
    ),
    (
        "control variation per step [V]",
        |r| (Some(r.theta.u_variation), Some(r.phi.u_variation)),
        3,
        1.0,
        ["—", "—", "—"],
    ),
];

/// The printed cell of one report for one row (`θ / φ`, or one number).
fn report_cell(report: &EvalReport, pick: Pick, digits: usize, scale: f64) -> String {
    let cell = |v: Option<f64>| v.map_or("—".to_string(), |x| format!("{:.digits$}", scale * x));
    match pick(report) {
        (t, None) => cell(t),
        (t, p) => format!("{} / {}", cell(t), cell(p)),
    }
}

/// The measured classical baselines of the distinct protocols among `protocols`, in order of
/// first appearance, labelled by what tells the protocols apart; and the runs without one.
fn classical_baselines(
    runs: &[RunResult],
    protocols: &[Result<Protocol, String>],
) -> (Vec<ClassicalBaseline>, Vec<String>) {
    let mut distinct: Vec<&Protocol> = Vec::new();
    let mut missing = Vec::new();
    for (run, protocol) in runs.iter().zip(protocols) {
        match protocol {
            Ok(p) if !distinct.contains(&p) => distinct.push(p),
            Ok(_) => {}
            Err(why) => missing.push(format!("{}: {why}", run.id)),
        }
    }
    let fields: Vec<BTreeMap<String, String>> = distinct
        .iter()
        .map(|p| {
            let mut f: BTreeMap<String, String> = serde_json::to_value(&p.env)
                .ok()
                .and_then(|v| v.as_object().cloned())
                .unwrap_or_default()
                .into_iter()
                .map(|(k, v)| (k, v.as_str().map_or_else(|| v.to_string(), str::to_string)))
                .collect();
            f.insert("trials".into(), p.trials.to_string());
            f.insert("seed".into(), p.seed.to_string());
            f
        })
        .collect();
    let varying: Vec<&String> = fields.first().map_or(vec![], |first| {
        first
            .keys()
            .filter(|k| fields.iter().any(|f| f.get(*k) != first.get(*k)))
            .collect()
    });
    let mut out = Vec::new();
    for (protocol, f) in distinct.iter().zip(&fields) {
        let suffix: Vec<String> = varying
            .iter()
            .map(|k| format!("{k}={}", f.get(*k).map_or("-", String::as_str)))
            .collect();
        match classical_reports(protocol) {
            Ok(reports) => {
                for r in reports.iter() {
                    let mut label = format!("{} (classical)", r.controller);
                    if !suffix.is_empty() {
                        label = format!("{label} · {}", suffix.join(" "));
                    }
                    out.push(ClassicalBaseline {
                        label,
                        controller: r.controller,
                        protocol: (*protocol).clone(),
                        report: r.report.clone(),
                    });
                }
            }
            Err(why) => missing.push(format!("protocol {}: {why}", suffix.join(" "))),
        }
    }
    (out, missing)
}

impl Comparison {
    /// Compares `runs` (grouped by label, methods in label order), with the classical baselines
    /// of the protocols their specs give ([`Protocol::of_spec`]).
    pub fn build(runs: &[RunResult]) -> Comparison {
        let protocols: Vec<Result<Protocol, String>> = runs.iter().map(Protocol::of_run).collect();
        Comparison::build_with_protocols(runs, &protocols)
    }

    /// [`Comparison::build`] with each run's protocol given (aligned with `runs`; an `Err` says
    /// why a run's is unknown), e.g. [`Protocol::of_train`] of what the run recorded.
    pub fn build_with_protocols(
        runs: &[RunResult],
        protocols: &[Result<Protocol, String>],
    ) -> Comparison {
        let (classical, classical_missing) = classical_baselines(runs, protocols);
        let labels = distinguishing_labels(runs);
        let relabelled: Vec<RunResult> = runs
            .iter()
            .zip(labels)
            .map(|(r, label)| RunResult { label, ..r.clone() })
            .collect();
        let runs = &relabelled[..];
        let mut groups: BTreeMap<&str, Vec<&RunResult>> = BTreeMap::new();
        for r in runs {
            groups.entry(r.label.as_str()).or_default().push(r);
        }
        let by_id: BTreeMap<&str, &RunResult> = runs.iter().map(|r| (r.id.as_str(), r)).collect();
        let methods: Vec<Method> = groups
            .iter()
            .map(|(label, rs)| Method {
                label: label.to_string(),
                runs: rs.iter().map(|r| r.id.clone()).collect(),
                reported: rs.iter().filter(|r| r.report.is_some()).count(),
            })
            .collect();
        let rows: Vec<Row> = ROWS
            .iter()
            .map(|(metric, pick, digits, scale, reference)| {
                let mut values = vec![];
                let mut cells = vec![];
                for rs in groups.values() {
                    let picked: Vec<(Option<f64>, Option<f64>)> = rs
                        .iter()
                        .map(|r| r.report.as_ref().map_or((None, None), pick))
                        .collect();
                    let theta: Vec<Option<f64>> = picked.iter().map(|p| p.0).collect();
                    let phi: Vec<Option<f64>> = picked.iter().map(|p| p.1).collect();
                    // A one-number metric (success rate) has no φ; neither has a metric that no
                    // run's φ reached (MSSE when φ never settled): then θ's cell alone.
                    let one_number = phi.iter().all(Option::is_none);
                    let t = Stat::of(&theta, *scale);
                    if one_number {
                        cells.push(t.cell(*digits));
                        values.push((t, None));
                    } else {
                        let p = Stat::of(&phi, *scale);
                        cells.push(format!("{} / {}", t.cell(*digits), p.cell(*digits)));
                        values.push((t, Some(p)));
                    }
                }
                Row {
                    metric,
                    values,
                    cells,
                    classical: classical
                        .iter()
                        .map(|b| report_cell(&b.report, *pick, *digits, *scale))
                        .collect(),
                    reference: *reference,
                }
            })
            .collect();
        let success_by_env_steps = bands(
            &methods,
            &by_id,
            |k| k == "eval/success_rate",
            Axis::EnvSteps,
        );
        let mae_by_env_steps = bands(
            &methods,
            &by_id,
            |k| k == "eval/theta_mae" || k == "eval/phi_mae",
            Axis::EnvSteps,
        );
        let success_by_updates = bands(
            &methods,
            &by_id,
            |k| k == "eval/success_rate",
            Axis::Updates,
        );
        let kl = kl_tracking(runs);
        let mut c = Comparison {
            methods,
            reference_columns: REFERENCE_COLUMNS,
            rows,
            success_by_updates,
            success_by_env_steps,
            mae_by_env_steps,
            kl,
            classical,
            classical_missing,
            markdown: String::new(),
        };
        c.markdown = c.render_markdown();
        c
    }

    fn render_markdown(&self) -> String {
        let mut md = String::from("| metric (θ / φ) |");
        for m in &self.methods {
            md.push_str(&format!(" {} (n={}) |", m.label, m.runs.len()));
        }
        for b in &self.classical {
            md.push_str(&format!(" {} |", b.label));
        }
        for c in REFERENCE_COLUMNS {
            md.push_str(&format!(" {c} |"));
        }
        md.push_str("\n|---|");
        md.push_str(&"---|".repeat(self.methods.len() + self.classical.len()));
        md.push_str("---|---|---|\n");
        for row in &self.rows {
            md.push_str(&format!("| {} |", row.metric));
            for c in row.cells.iter().chain(&row.classical) {
                md.push_str(&format!(" {c} |"));
            }
            md.push_str(&format!(
                " {} | {} | {} |\n",
                row.reference[0], row.reference[1], row.reference[2]
            ));
        }
        let mut protocols: Vec<&Protocol> = Vec::new();
        for b in &self.classical {
            if !protocols.contains(&&b.protocol) {
                protocols.push(&b.protocol);
            }
        }
        if !protocols.is_empty() {
            let described: Vec<String> = protocols
                .iter()
                .map(|p| {
                    format!(
                        "{} trials, seed {:#X}, randomization {}",
                        p.trials,
                        p.seed,
                        p.env.randomization.name()
                    )
                })
                .collect();
            md.push_str(&format!(
                "\n(classical) columns: fl, pid and fl-i (`gyro-server baselines`) measured on the runs' own evaluation protocol ({}), not taken from the report.\n",
                described.join("; ")
            ));
        }
        if !self.classical_missing.is_empty() {
            md.push_str(&format!(
                "\nNo classical baselines for: {}.\n",
                self.classical_missing.join("; ")
            ));
        }
        if !self.success_by_env_steps.is_empty() {
            for (what, curves, scale, digits, unit) in [
                ("success", &self.success_by_env_steps, 100.0, 1, " %"),
                (
                    "MAE (mean of θ and φ, rad)",
                    &self.mae_by_env_steps,
                    1.0,
                    3,
                    "",
                ),
            ] {
                md.push_str(&format!(
                    "\n| method | {what} at each evaluation (mean over seeds), by environment steps |\n|---|---|\n"
                ));
                for band in curves {
                    let cells: Vec<String> = band
                        .points
                        .iter()
                        .map(|p| format!("{:.1}k: {:.digits$}{unit}", p.x / 1e3, scale * p.mean))
                        .collect();
                    md.push_str(&format!("| {} | {} |\n", band.label, cells.join(", ")));
                }
            }
        }
        if let Some(kl) = &self.kl {
            md.push_str(
                "\n| run | mean D̄ over the second half | relative to ε |\n|---|---:|---:|\n",
            );
            for t in &kl.traces {
                md.push_str(&format!(
                    "| {} | {:.3} | {:+.1} % |\n",
                    t.label, t.second_half_mean, t.relative_percent
                ));
            }
        }
        md
    }

    /// Writes `comparison.md`, `comparison.json` and the plots (`learning_curves.svg`, and where
    /// the runs have them `learning_curves_env_steps.svg`, `mae_env_steps.svg`,
    /// `kl_tracking.svg`) into `out`.
    pub fn write(&self, out: &Path) -> crate::Result<()> {
        let io = |source| crate::LearnerError::Io {
            path: out.to_path_buf(),
            source,
        };
        std::fs::create_dir_all(out).map_err(io)?;
        if !self.success_by_env_steps.is_empty() {
            crate::plot::bands(
                &out.join("learning_curves_env_steps.svg"),
                &self.success_by_env_steps,
                "success rate (mean ± std over seeds)",
                "environment steps",
                0.0..1.0,
            )?;
            crate::plot::bands(
                &out.join("mae_env_steps.svg"),
                &self.mae_by_env_steps,
                "MAE, mean of θ and φ [rad] (mean ± std over seeds)",
                "environment steps",
                0.0..std::f64::consts::PI,
            )?;
        }
        crate::plot::bands(
            &out.join("learning_curves.svg"),
            &self.success_by_updates,
            "success rate (mean ± std over seeds)",
            "updates",
            0.0..1.0,
        )?;
        if let Some(kl) = &self.kl {
            let mut series: Vec<(String, Vec<(f64, f64)>)> = kl
                .traces
                .iter()
                .map(|t| (t.label.clone(), t.points.clone()))
                .collect();
            let x_end = series
                .iter()
                .flat_map(|(_, p)| p.iter().map(|q| q.0))
                .fold(1.0, f64::max);
            let eps = kl.budget;
            series.push((format!("budget ε = {eps}"), vec![(0.0, eps), (x_end, eps)]));
            let y_hi = series
                .iter()
                .flat_map(|(_, p)| p.iter().map(|q| q.1))
                .fold(eps * 1.5, f64::max);
            crate::plot::curves(
                &out.join("kl_tracking.svg"),
                &series,
                "KL EMA against the budget",
                "updates",
                0.0..y_hi,
            )?;
        }
        std::fs::write(out.join("comparison.md"), &self.markdown).map_err(io)?;
        let json = serde_json::to_string_pretty(self)
            .map_err(|e| crate::LearnerError::Invalid(format!("comparison.json: {e}")))?;
        std::fs::write(out.join("comparison.json"), json).map_err(io)?;
        Ok(())
    }
}

/// A dataset as a method label shows it: a preset's name, a file's stem.
fn dataset_name(d: &str) -> String {
    Path::new(d)
        .file_stem()
        .map_or_else(|| d.to_string(), |s| s.to_string_lossy().into_owned())
}

/// What a spec sets, as (key, value) for telling runs apart: its settings, its dataset and its
/// environment fields (not its seed, which is what a method averages over).
fn spec_fields(spec: &RunSpec) -> BTreeMap<String, String> {
    let mut fields: BTreeMap<String, String> = spec
        .settings
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    fields.insert(
        "dataset".into(),
        spec.dataset.as_deref().map_or("none".into(), dataset_name),
    );
    for (k, v) in spec.env.iter().flatten() {
        let v = v.as_str().map_or_else(|| v.to_string(), str::to_string);
        fields.insert(format!("env.{k}"), v);
    }
    for (k, v) in [
        ("offline_steps", spec.offline_steps),
        ("online_steps", spec.online_steps),
    ] {
        fields.insert(k.into(), v.map_or("-".into(), |n| n.to_string()));
    }
    fields
}

/// Each run's method label: its label, and where runs of one label differ in what their specs
/// set, those fields (`trqam · dataset=mixed hidden=128x2`), so that only seeds are averaged.
fn distinguishing_labels(runs: &[RunResult]) -> Vec<String> {
    let mut groups: BTreeMap<&str, Vec<usize>> = BTreeMap::new();
    for (i, r) in runs.iter().enumerate() {
        groups.entry(r.label.as_str()).or_default().push(i);
    }
    let mut labels: Vec<String> = runs.iter().map(|r| r.label.clone()).collect();
    for members in groups.values() {
        let fields: Vec<BTreeMap<String, String>> = members
            .iter()
            .filter_map(|&i| runs[i].spec.as_ref().map(spec_fields))
            .collect();
        if members.len() < 2 || fields.len() < members.len() {
            continue;
        }
        let keys: std::collections::BTreeSet<&String> =
            fields.iter().flat_map(|f| f.keys()).collect();
        let varying: Vec<&String> = keys
            .into_iter()
            .filter(|k| {
                let first = fields[0].get(*k);
                fields.iter().any(|f| f.get(*k) != first)
            })
            .collect();
        if varying.is_empty() {
            continue;
        }
        for (&i, f) in members.iter().zip(&fields) {
            let parts: Vec<String> = varying
                .iter()
                .map(|k| format!("{k}={}", f.get(*k).map_or("-", String::as_str)))
                .collect();
            labels[i] = format!("{} · {}", runs[i].label, parts.join(" "));
        }
    }
    labels
}

/// Every run that logged `trqam/kl_ema`, against the budget (the last run's `trqam/kl_budget`
/// that has one); `None` without any.
fn kl_tracking(runs: &[RunResult]) -> Option<KlTracking> {
    let mut traces = Vec::new();
    let mut budget = None;
    for r in runs {
        let points: Vec<(f64, f64)> = r
            .events
            .iter()
            .filter(|e| e.key == "trqam/kl_ema")
            .map(|e| (e.step as f64, e.value))
            .collect();
        if !points.is_empty() {
            budget = r
                .events
                .iter()
                .find(|e| e.key == "trqam/kl_budget")
                .map(|e| e.value)
                .or(budget);
            traces.push((r, points));
        }
    }
    let eps = budget?;
    Some(KlTracking {
        budget: eps,
        traces: traces
            .into_iter()
            .map(|(r, points)| {
                let half = &points[points.len() / 2..];
                let m = mean_std(&half.iter().map(|p| p.1).collect::<Vec<_>>()).0;
                KlTrace {
                    run: r.id.clone(),
                    label: r.label.clone(),
                    second_half_mean: m,
                    relative_percent: 100.0 * (m / eps - 1.0),
                    points,
                }
            })
            .collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use gyro_sim::eval::AxisMetrics;

    fn axis(mae: f64, msse: Option<f64>) -> AxisMetrics {
        AxisMetrics {
            mae,
            msse,
            in_bounds: 1.0,
            unsteady: 0.0,
            rise_time: Some(0.5),
            settling_time: Some(0.8),
            u_mean: 1.0,
            u_variation: 0.01,
            u_variation_per_sample: 0.05,
        }
    }

    fn run(id: &str, label: &str, success: Option<f64>, evals: &[(u64, f64, f64)]) -> RunResult {
        let mut events = vec![];
        for &(step, env_steps, rate) in evals {
            for (key, value) in [
                ("eval/success_rate", rate),
                ("eval/env_steps", env_steps),
                ("eval/theta_mae", 1.0 - rate),
                ("eval/phi_mae", 0.5 - rate / 2.0),
            ] {
                events.push(MetricEvent {
                    key: key.into(),
                    value,
                    step,
                    time: 0.0,
                });
            }
        }
        RunResult {
            id: id.into(),
            label: label.into(),
            spec: None,
            report: success.map(|s| EvalReport {
                trials: 10,
                success_rate: s,
                theta: axis(0.1, Some(0.01)),
                phi: axis(0.2, None),
            }),
            events,
        }
    }

    #[test]
    fn methods_are_mean_and_std_over_their_seeds() {
        let runs = [
            run(
                "a0",
                "sac",
                Some(0.9),
                &[(100, 400.0, 0.5), (200, 800.0, 0.8)],
            ),
            run(
                "a1",
                "sac",
                Some(0.7),
                &[(100, 400.0, 0.3), (200, 800.0, 0.6)],
            ),
            run("b0", "bc", None, &[(100, 0.0, 0.1)]),
        ];
        let c = Comparison::build(&runs);
        assert_eq!(
            c.methods
                .iter()
                .map(|m| m.label.as_str())
                .collect::<Vec<_>>(),
            ["bc", "sac"]
        );
        let success = &c.rows[0];
        assert_eq!(success.cells, ["—", "80.0 ± 10.0"]);
        let (t, phi) = &success.values[1];
        assert!((t.mean.unwrap() - 80.0).abs() < 1e-12 && (t.std.unwrap() - 10.0).abs() < 1e-12);
        assert!(phi.is_none());
        // φ's MSSE is missing in every report: θ's cell alone.
        assert_eq!(c.rows[2].cells[1], "0.0100 ± 0.0000");
        // Curves: per x, mean ± std over the runs measured there.
        let sac = &c.success_by_updates[1];
        assert_eq!(sac.points.len(), 2);
        assert!((sac.points[1].mean - 0.7).abs() < 1e-12);
        assert!((sac.points[1].std - 0.1).abs() < 1e-12);
        assert_eq!(sac.points[1].n, 2);
        // bc's only evaluation is offline (0 environment steps): no env-step curve for it.
        assert_eq!(c.success_by_env_steps.len(), 1);
        // MAE: per run the mean of θ and φ, then over runs.
        let mae = &c.mae_by_env_steps[0].points[0];
        let per_run = [(0.5 + 0.25) / 2.0, (0.7 + 0.35) / 2.0];
        assert!((mae.mean - (per_run[0] + per_run[1]) / 2.0).abs() < 1e-12);
        assert!(c
            .markdown
            .contains("| success rate [%] | — | 80.0 ± 10.0 | — | — | — |"));
        assert!(c.markdown.contains("| sac | 0.4k: 40.0 %, 0.8k: 70.0 % |"));
        assert!(c.kl.is_none());
    }

    #[test]
    fn partial_methods_say_how_many_runs_a_cell_averages() {
        let runs = [
            run("a0", "sac", Some(0.9), &[]),
            run("a1", "sac", None, &[]),
            run("a2", "sac", Some(0.5), &[]),
        ];
        let c = Comparison::build(&runs);
        assert_eq!(c.rows[0].cells, ["70.0 ± 20.0 (2/3)"]);
        assert_eq!(c.methods[0].reported, 2);
        assert!(c.markdown.starts_with("| metric (θ / φ) | sac (n=3) |"));
    }

    #[test]
    fn kl_tracking_is_relative_to_the_budget() {
        let mut r = run("t0", "trqam", Some(1.0), &[]);
        for (step, v) in [(1, 9.0), (2, 9.0), (3, 1.0), (4, 3.0)] {
            r.events.push(MetricEvent {
                key: "trqam/kl_ema".into(),
                value: v,
                step,
                time: 0.0,
            });
        }
        r.events.push(MetricEvent {
            key: "trqam/kl_budget".into(),
            value: 2.0,
            step: 1,
            time: 0.0,
        });
        let c = Comparison::build(&[r]);
        let kl = c.kl.unwrap();
        assert_eq!(kl.budget, 2.0);
        assert_eq!(kl.traces[0].second_half_mean, 2.0);
        assert_eq!(kl.traces[0].relative_percent, 0.0);
        assert!(c.markdown.contains("| trqam | 2.000 | +0.0 % |"));
    }

    #[test]
    fn runs_that_differ_in_more_than_their_seed_are_different_methods() {
        let spec = |json: &str| Some(serde_json::from_str::<RunSpec>(json).unwrap());
        let mut runs = vec![
            run("a", "trqam", Some(1.0), &[]),
            run("b", "trqam", Some(0.5), &[]),
            run("c", "trqam", Some(0.7), &[]),
            run("d", "bc", Some(0.1), &[]),
        ];
        runs[0].spec =
            spec(r#"{"algo":"trqam","dataset":"fl-noisy","seed":0,"settings":{"hidden":"64x2"}}"#);
        runs[1].spec = spec(
            r#"{"algo":"trqam","dataset":"runs/x/mixed.safetensors","seed":0,"settings":{"hidden":"64x2"}}"#,
        );
        runs[2].spec =
            spec(r#"{"algo":"trqam","dataset":"fl-noisy","seed":1,"settings":{"hidden":"64x2"}}"#);
        runs[3].spec = spec(r#"{"algo":"bc","dataset":"mixed","seed":0}"#);
        let c = Comparison::build(&runs);
        let labels: Vec<&str> = c.methods.iter().map(|m| m.label.as_str()).collect();
        assert_eq!(
            labels,
            ["bc", "trqam · dataset=fl-noisy", "trqam · dataset=mixed"]
        );
        assert_eq!(c.methods[1].runs, ["a", "c"]);
        // Seeds alone: the label alone.
        let same = Comparison::build(&[runs[0].clone(), runs[2].clone()]);
        assert_eq!(same.methods[0].label, "trqam");
    }

    #[test]
    fn measured_classical_baselines_stand_beside_the_methods_one_set_per_protocol() {
        let spec = |json: &str| Some(serde_json::from_str::<RunSpec>(json).unwrap());
        let mut runs = vec![
            run("a", "bc", Some(0.5), &[]),
            run("b", "bc", Some(0.7), &[]),
            run("c", "sac", None, &[]),
            run("d", "sac", None, &[]),
        ];
        // Two seeds of a finished method on the nominal model: their reports say 10 trials.
        runs[0].spec = spec(r#"{"algo":"bc","dataset":"fl-noisy","seed":0}"#);
        // The second trained on another reward: the evaluation does not see it, so no second
        // set of classical columns.
        runs[1].spec =
            spec(r#"{"algo":"bc","dataset":"fl-noisy","seed":1,"env":{"reward":{"k":0.02}}}"#);
        // A run still training under `report` randomization: its planned final trial count.
        runs[2].spec = spec(
            r#"{"algo":"sac","online_steps":10,"settings":{"final_eval_trials":7},"env":{"randomization":"report"}}"#,
        );
        // A run whose protocol cannot be known.
        runs[3].spec = None;
        let c = Comparison::build(&runs);
        let names = classical::names();
        assert_eq!(c.classical.len(), 2 * names.len());
        let nominal = EnvConfig::default();
        let report_env = EnvConfig {
            randomization: gyro_sim::config::Randomization::Report,
            ..EnvConfig::default()
        };
        for (i, b) in c.classical.iter().enumerate() {
            let (env, trials, tag) = if i < names.len() {
                (&nominal, 10, "randomization=none trials=10")
            } else {
                (&report_env, 7, "randomization=report trials=7")
            };
            let name = names[i % names.len()];
            assert_eq!(b.controller, name);
            assert_eq!(b.label, format!("{name} (classical) · {tag}"));
            assert_eq!(
                b.protocol,
                Protocol {
                    env: env.clone(),
                    trials,
                    seed: DEFAULT_EVAL_SEED
                }
            );
            // The protocol's own evaluation, independently of the cache.
            let mut policy = classical::by_name(name).unwrap();
            let want = gyro_sim::evaluate(
                policy.as_mut(),
                &gyro_sim::EvalOptions {
                    env: env.clone(),
                    trials,
                    ..gyro_sim::EvalOptions::default()
                },
            )
            .unwrap();
            assert_eq!(b.report, want, "{}", b.label);
            assert_eq!(
                c.rows[0].classical[i],
                format!("{:.1}", 100.0 * want.success_rate)
            );
            assert_eq!(
                c.rows[1].classical[i],
                format!("{:.3} / {:.3}", want.theta.mae, want.phi.mae)
            );
        }
        assert_eq!(c.classical_missing, ["d: no spec recorded"]);
        let header = c.markdown.lines().next().unwrap();
        assert!(
            header.contains(
                "| fl (classical) · randomization=none trials=10 | pid (classical) · randomization=none trials=10 |"
            ),
            "{header}"
        );
        assert!(header.ends_with(&format!("{} |", REFERENCE_COLUMNS[2])));
        let separator = c.markdown.lines().nth(1).unwrap();
        // metric, 3 methods (bc, bc on the other reward, sac), 6 classical, 3 reference columns
        assert_eq!(separator.matches("---").count(), 1 + 3 + 6 + 3);
        assert!(c
            .markdown
            .contains("No classical baselines for: d: no spec recorded."));
        let json = serde_json::to_value(&c).unwrap();
        assert_eq!(json["classical"].as_array().unwrap().len(), 6);
        assert_eq!(json["classical"][4]["controller"], "pid");
        assert_eq!(
            json["classical"][4]["protocol"]["env"]["randomization"],
            "report"
        );
        assert_eq!(json["rows"][0]["classical"].as_array().unwrap().len(), 6);
        // One protocol: plain labels. The second build reads the cache: the same reports.
        let one = Comparison::build(&runs[..2]);
        let labels: Vec<&str> = one.classical.iter().map(|b| b.label.as_str()).collect();
        assert_eq!(
            labels,
            ["fl (classical)", "pid (classical)", "fl-i (classical)"]
        );
        assert!(one.classical_missing.is_empty());
        let protocol = one.classical[0].protocol.clone();
        assert!(Arc::ptr_eq(
            &classical_reports(&protocol).unwrap(),
            &classical_reports(&protocol).unwrap()
        ));
    }

    #[test]
    fn a_dataset_file_gives_its_recorded_environment() {
        let dir = std::env::temp_dir().join(format!("gyro-compare-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("tiny.safetensors");
        let mut preset = crate::datagen::preset("random").unwrap();
        preset.episodes = 1;
        preset.parallel = 1;
        preset.env.randomization = gyro_sim::config::Randomization::OriginalCode;
        crate::datagen::generate(&preset, |_| true)
            .unwrap()
            .save(&path)
            .unwrap();
        let spec: RunSpec = serde_json::from_value(serde_json::json!({
            "algo": "bc",
            "dataset": path.to_str().unwrap(),
            "env": {"substeps": 8},
        }))
        .unwrap();
        let p = Protocol::of_spec(&spec).unwrap();
        assert_eq!(
            p.env,
            EnvConfig {
                substeps: 8,
                ..preset.env.clone()
            }
        );
        assert_eq!(p.trials, TrainConfig::default().final_eval_trials);
        std::fs::write(&path, b"not a dataset").unwrap();
        let err = Protocol::of_spec(&spec).unwrap_err();
        assert!(err.contains("tiny.safetensors"), "{err}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
