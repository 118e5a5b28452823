//! A sweep: many runs of one experiment — algorithms × seeds × settings — described by one JSON
//! file and expanded into ordinary [`RunSpec`]s, each validated by [`super::plan`] before anything
//! starts.
//!
//! ```json
//! {
//!   "name": "flow-comparison",
//!   "description": "BC, QAM, TRQAM, TRQAM-external, FQL on fl-noisy, 3 seeds",
//!   "base": {"dataset": "fl-noisy", "offline_steps": 3000, "online_steps": 25000,
//!            "settings": {"hidden": "64x2", "eval_every": 5000}},
//!   "runs": [{"algo": "bc"}, {"algo": "trqam", "settings": {"lambda_mode": "external"}}],
//!   "grid": {"seed": [0, 1, 2], "settings.critic_hidden": ["64x2"]},
//!   "execution": "local"
//! }
//! ```
//!
//! | field | meaning |
//! |---|---|
//! | `name` | required; letters, digits, `.`, `_`, `-` (at most 64) |
//! | `description` | free text |
//! | `base` | the fields every run shares: a run spec's fields (`algo`, `dataset`, `offline_steps`, `online_steps`, `seed`, `settings`, `env`) and `randomization` (short for `env.randomization`) |
//! | `runs` | an explicit list of such overlays, each on top of `base` (`settings` and `env` merge key by key); absent: one run, `base` itself |
//! | `grid` | axis → list of values; every combination is applied to every entry of `runs`. Axes: `algo`, `dataset`, `seed`, `offline_steps`, `online_steps`, `randomization`, `settings.KEY` (any setting), `env.KEY` (any environment field) |
//! | `execution` | `local` (default: the learner service trains the runs) or `external` (workers elsewhere train them, `gyro-server train --sweep FILE --index I`, and report to the service) |
//!
//! Order: run `i` is grid combination `i / len(runs)` applied to entry `i % len(runs)`; the grid's
//! combinations count in mixed radix over the axes sorted by name, the last axis fastest. So with
//! `grid: {seed: [0, 1, 2]}` every method's first seed comes before any second seed, and a
//! partly trained sweep already compares every method.
//!
//! A sweep of more than [`MAX_SWEEP_RUNS`] runs, an empty axis, an unknown field or axis, and an
//! axis that an entry of `runs` also sets are refused before anything is built; a run that does
//! not validate is refused with its index and what makes it different from the others.

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::{Deserialize, Deserializer, Serialize};
use serde_json::Value;

use super::spec::{plan, Plan, RunSpec};

/// The most runs one sweep may have.
pub const MAX_SWEEP_RUNS: usize = 10_000;

/// Who trains a sweep's runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Execution {
    /// The learner service, as it trains any run.
    #[default]
    Local,
    /// Workers elsewhere (a Kubernetes Indexed Job, compose containers) that report to the
    /// learner service.
    External,
}

impl Execution {
    pub fn as_str(self) -> &'static str {
        match self {
            Execution::Local => "local",
            Execution::External => "external",
        }
    }
}

/// A sweep file.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepSpec {
    pub name: String,
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub description: String,
    #[serde(default)]
    pub base: RunOverlay,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub runs: Vec<RunOverlay>,
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub grid: BTreeMap<String, Vec<Value>>,
    #[serde(default)]
    pub execution: Execution,
}

/// Some fields of a run spec, laid over another.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunOverlay {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub algo: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dataset: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub offline_steps: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub online_steps: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    #[serde(
        default,
        deserialize_with = "scalar_settings",
        skip_serializing_if = "BTreeMap::is_empty"
    )]
    pub settings: BTreeMap<String, String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub env: Option<serde_json::Map<String, Value>>,
    /// Short for `env.randomization`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub randomization: Option<String>,
}

fn scalar_settings<'de, D: Deserializer<'de>>(d: D) -> Result<BTreeMap<String, String>, D::Error> {
    use serde::de::Error;
    let raw: BTreeMap<String, Value> = BTreeMap::deserialize(d)?;
    raw.into_iter()
        .map(|(k, v)| scalar(&v).map(|s| (k.clone(), s)).ok_or(()))
        .collect::<Result<_, ()>>()
        .map_err(|_| D::Error::custom("settings must be strings, numbers or booleans"))
}

/// A setting's value as the run spec keeps it.
fn scalar(v: &Value) -> Option<String> {
    match v {
        Value::String(s) => Some(s.clone()),
        Value::Number(n) => Some(n.to_string()),
        Value::Bool(b) => Some(b.to_string()),
        _ => None,
    }
}

/// One run of a sweep.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SweepRun {
    pub index: usize,
    /// The run's spec, before [`plan`] fills its defaults.
    pub spec: RunSpec,
    /// What sets this run apart: the fields its `runs` entry gives and its grid values, as
    /// `key=value` in a stable order (`algo=trqam settings.lambda_mode=external seed=1`).
    pub coordinates: String,
}

/// The fields of an overlay, as (axis name, value) pairs.
fn overlay_fields(o: &RunOverlay) -> Vec<(String, Value)> {
    let mut out = vec![];
    if let Some(a) = &o.algo {
        out.push(("algo".into(), Value::from(a.clone())));
    }
    if let Some(d) = &o.dataset {
        out.push(("dataset".into(), Value::from(d.clone())));
    }
    if let Some(n) = o.offline_steps {
        out.push(("offline_steps".into(), Value::from(n)));
    }
    if let Some(n) = o.online_steps {
        out.push(("online_steps".into(), Value::from(n)));
    }
    if let Some(n) = o.seed {
        out.push(("seed".into(), Value::from(n)));
    }
    if let Some(r) = &o.randomization {
        out.push(("randomization".into(), Value::from(r.clone())));
    }
    for (k, v) in &o.settings {
        out.push((format!("settings.{k}"), Value::from(v.clone())));
    }
    for (k, v) in o.env.iter().flatten() {
        out.push((format!("env.{k}"), v.clone()));
    }
    out
}

/// Sets one axis of `spec` to `value`.
fn set_axis(spec: &mut RunSpec, axis: &str, value: &Value) -> Result<(), String> {
    let text = |what: &str| {
        value
            .as_str()
            .map(str::to_string)
            .ok_or_else(|| format!("`{axis}` takes {what}, got {value}"))
    };
    let count = || {
        value
            .as_u64()
            .ok_or_else(|| format!("`{axis}` takes non-negative integers, got {value}"))
    };
    match axis {
        "algo" => spec.algo = text("algorithm names")?,
        "dataset" => spec.dataset = Some(text("dataset names")?),
        "seed" => spec.seed = Some(count()?),
        "offline_steps" => spec.offline_steps = Some(count()?),
        "online_steps" => spec.online_steps = Some(count()?),
        "randomization" => {
            let r = text("randomization presets (none, report, original-code)")?;
            spec.env
                .get_or_insert_with(Default::default)
                .insert("randomization".into(), Value::from(r));
        }
        _ => {
            if let Some(key) = axis.strip_prefix("settings.").filter(|k| !k.is_empty()) {
                let v = scalar(value).ok_or_else(|| {
                    format!("`{axis}` takes strings, numbers or booleans, got {value}")
                })?;
                spec.settings.insert(key.to_string(), v);
            } else if let Some(key) = axis.strip_prefix("env.").filter(|k| !k.is_empty()) {
                spec.env
                    .get_or_insert_with(Default::default)
                    .insert(key.to_string(), value.clone());
            } else {
                return Err(format!(
                    "unknown grid axis `{axis}` (axes: algo, dataset, seed, offline_steps, \
                     online_steps, randomization, settings.KEY, env.KEY)"
                ));
            }
        }
    }
    Ok(())
}

/// `base` with `overlay`'s fields set on it.
fn lay_over(base: &RunSpec, overlay: &RunOverlay) -> Result<RunSpec, String> {
    let mut spec = base.clone();
    for (axis, value) in overlay_fields(overlay) {
        set_axis(&mut spec, &axis, &value)?;
    }
    Ok(spec)
}

fn describe(value: &Value) -> String {
    match value {
        Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

/// A sweep name: letters, digits, `.`, `_`, `-`; at most 64; not starting with `.` or `-`.
pub fn valid_name(name: &str) -> bool {
    (1..=64).contains(&name.len())
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'))
        && !name.starts_with(['.', '-'])
}

impl SweepSpec {
    /// Parses a sweep file's text; errors say what is wrong and where.
    pub fn parse(text: &str) -> Result<SweepSpec, String> {
        serde_json::from_str(text).map_err(|e| format!("not a sweep spec: {e}"))
    }

    /// How many runs the sweep has (checked against [`MAX_SWEEP_RUNS`] without expanding it).
    pub fn size(&self) -> Result<usize, String> {
        let mut n = self.runs.len().max(1);
        for (axis, values) in &self.grid {
            if values.is_empty() {
                return Err(format!(
                    "grid axis `{axis}` is empty (give it at least one value)"
                ));
            }
            n = n.saturating_mul(values.len());
        }
        if n > MAX_SWEEP_RUNS {
            return Err(format!(
                "the sweep has {n} runs; at most {MAX_SWEEP_RUNS} are allowed"
            ));
        }
        Ok(n)
    }

    /// Every run of the sweep, in order (see the module doc); nothing is validated beyond the
    /// sweep's own structure.
    pub fn expand(&self) -> Result<Vec<SweepRun>, String> {
        if !valid_name(&self.name) {
            return Err(format!(
                "sweep name `{}` must be 1–64 letters, digits, `.`, `_` or `-`, not starting \
                 with `.` or `-`",
                self.name
            ));
        }
        let n = self.size()?;
        let base = lay_over(&RunSpec::default(), &self.base).map_err(|e| format!("base: {e}"))?;
        let entries: Vec<RunOverlay> = if self.runs.is_empty() {
            vec![RunOverlay::default()]
        } else {
            self.runs.clone()
        };
        let mut laid = Vec::with_capacity(entries.len());
        for (i, entry) in entries.iter().enumerate() {
            let fields = overlay_fields(entry);
            for (axis, _) in &fields {
                let varied = self.grid.contains_key(axis)
                    || (axis == "randomization" && self.grid.contains_key("env.randomization"))
                    || (axis == "env.randomization" && self.grid.contains_key("randomization"));
                if varied {
                    return Err(format!(
                        "runs[{i}] sets `{axis}`, which the grid varies: set it in one place"
                    ));
                }
            }
            let spec = lay_over(&base, entry).map_err(|e| format!("runs[{i}]: {e}"))?;
            laid.push((spec, fields));
        }
        let axes: Vec<(&String, &Vec<Value>)> = self.grid.iter().collect();
        let mut out = Vec::with_capacity(n);
        for index in 0..n {
            let (entry, mut combo) = (index % laid.len(), index / laid.len());
            let (spec, fields) = &laid[entry];
            let mut spec = spec.clone();
            let mut chosen = vec![None; axes.len()];
            for (a, (_, values)) in axes.iter().enumerate().rev() {
                chosen[a] = Some(&values[combo % values.len()]);
                combo /= values.len();
            }
            let mut coordinates: Vec<String> = fields
                .iter()
                .map(|(k, v)| format!("{k}={}", describe(v)))
                .collect();
            for ((axis, _), value) in axes.iter().zip(chosen) {
                let value = value.expect("every axis chose a value");
                set_axis(&mut spec, axis, value).map_err(|e| format!("grid: {e}"))?;
                coordinates.push(format!("{axis}={}", describe(value)));
            }
            out.push(SweepRun {
                index,
                spec,
                coordinates: coordinates.join(" "),
            });
        }
        Ok(out)
    }

    /// Expands the sweep and validates every run by [`plan`] (datasets resolved by
    /// `resolve_file`); the first run that does not validate is the error, with its index and
    /// coordinates.
    pub fn plan(
        &self,
        resolve_file: &dyn Fn(&str) -> Result<PathBuf, String>,
    ) -> Result<Vec<(SweepRun, Plan)>, String> {
        let runs = self.expand()?;
        let mut out = Vec::with_capacity(runs.len());
        for run in runs {
            let plan = plan(&run.spec, resolve_file).map_err(|e| {
                let at = if run.coordinates.is_empty() {
                    String::new()
                } else {
                    format!(" ({})", run.coordinates)
                };
                format!("run {}{at}: {e}", run.index)
            })?;
            out.push((run, plan));
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn no_files(name: &str) -> Result<PathBuf, String> {
        Err(format!("dataset `{name}` is neither a preset nor a file"))
    }

    fn sweep(json: &str) -> SweepSpec {
        SweepSpec::parse(json).unwrap()
    }

    #[test]
    fn runs_times_grid_in_documented_order() {
        let s = sweep(
            r#"{"name":"t","base":{"online_steps":10,"settings":{"hidden":"8x2"}},
                "runs":[{"algo":"sac"},{"algo":"td3","settings":{"preset":"report"}}],
                "grid":{"seed":[0,1,2],"randomization":["none","report"]}}"#,
        );
        let runs = s.expand().unwrap();
        assert_eq!(runs.len(), 12);
        // Entries fastest, then the grid's axes by name, the last (`seed`) fastest.
        let seen: Vec<(String, Option<u64>, String)> = runs
            .iter()
            .map(|r| {
                (
                    r.spec.algo.clone(),
                    r.spec.seed,
                    r.spec.env.as_ref().unwrap()["randomization"]
                        .as_str()
                        .unwrap()
                        .to_string(),
                )
            })
            .collect();
        assert_eq!(seen[0], ("sac".into(), Some(0), "none".into()));
        assert_eq!(seen[1], ("td3".into(), Some(0), "none".into()));
        assert_eq!(seen[2], ("sac".into(), Some(1), "none".into()));
        assert_eq!(seen[6], ("sac".into(), Some(0), "report".into()));
        assert_eq!(runs[1].spec.settings["hidden"], "8x2");
        assert_eq!(runs[1].spec.settings["preset"], "report");
        assert_eq!(
            runs[3].coordinates,
            "algo=td3 settings.preset=report randomization=none seed=1"
        );
        assert!(s.plan(&no_files).is_ok());
    }

    #[test]
    fn one_run_without_runs_or_grid() {
        let s = sweep(r#"{"name":"one","base":{"algo":"sac","online_steps":5}}"#);
        let runs = s.expand().unwrap();
        assert_eq!(runs.len(), 1);
        assert_eq!(runs[0].coordinates, "");
        assert_eq!(runs[0].spec.algo, "sac");
    }

    #[test]
    fn settings_and_env_axes_reach_the_run_spec() {
        let s = sweep(
            r#"{"name":"g","base":{"algo":"sac","online_steps":5,"env":{"friction":"table3"}},
                "grid":{"settings.tau":[0.01,0.02],"env.inertia_scale":[1.0,1.5],"settings.ok":[true]}}"#,
        );
        let runs = s.expand().unwrap();
        assert_eq!(runs.len(), 4);
        assert_eq!(runs[3].spec.settings["tau"], "0.02");
        assert_eq!(runs[3].spec.settings["ok"], "true");
        let env = runs[3].spec.env.as_ref().unwrap();
        assert_eq!(env["inertia_scale"], serde_json::json!(1.5));
        assert_eq!(env["friction"], serde_json::json!("table3"));
        // `ok` is no SAC setting: the run's validation names it, with the run's index.
        let e = s.plan(&no_files).err().unwrap();
        assert!(e.starts_with("run 0 (") && e.contains("ok"), "{e}");
    }

    #[test]
    fn bad_sweeps_are_clear_errors() {
        let parse_errors = [
            (r#"{"name":"x","grid":{"seed":[0]},"extra":1}"#, "extra"),
            (r#"{"name":"x","base":{"algo":"sac","typo":1}}"#, "typo"),
            (
                r#"{"name":"x","runs":[{"settings":{"a":[1]}}]}"#,
                "settings",
            ),
            (r#"{"name":"x","execution":"cloud"}"#, "cloud"),
            (r#"{"grid":{}}"#, "name"),
            (r#"[1, 2]"#, "sweep"),
        ];
        for (json, needle) in parse_errors {
            let e = SweepSpec::parse(json).unwrap_err();
            assert!(e.contains(needle), "{json}: {e}");
        }
        let expand_errors = [
            (
                r#"{"name":"x","grid":{"seed":[]}}"#,
                "grid axis `seed` is empty",
            ),
            (
                r#"{"name":"x","grid":{"color":[1]}}"#,
                "unknown grid axis `color`",
            ),
            (
                r#"{"name":"x","grid":{"seed":["a"]}}"#,
                "non-negative integers",
            ),
            (
                r#"{"name":"x","grid":{"seed":[-1]}}"#,
                "non-negative integers",
            ),
            (r#"{"name":"x","grid":{"algo":[3]}}"#, "algorithm names"),
            (r#"{"name":"x","grid":{"settings.h":[[1]]}}"#, "settings.h"),
            (r#"{"name":"a/b"}"#, "sweep name"),
            (r#"{"name":""}"#, "sweep name"),
            (
                r#"{"name":"x","runs":[{"seed":1}],"grid":{"seed":[0,1]}}"#,
                "runs[0] sets `seed`, which the grid varies",
            ),
            (
                r#"{"name":"x","runs":[{"randomization":"report"}],"grid":{"env.randomization":["none"]}}"#,
                "which the grid varies",
            ),
        ];
        for (json, needle) in expand_errors {
            let e = sweep(json).expand().unwrap_err();
            assert!(e.contains(needle), "{json}: {e}");
        }
        // Oversized: refused by counting, before anything is expanded.
        let big: Vec<u64> = (0..101).collect();
        let s = SweepSpec {
            name: "big".into(),
            grid: [
                (
                    "seed".to_string(),
                    big.iter().map(|&v| Value::from(v)).collect(),
                ),
                (
                    "online_steps".to_string(),
                    big.iter().map(|&v| Value::from(v)).collect(),
                ),
            ]
            .into(),
            ..SweepSpec::default()
        };
        let e = s.expand().unwrap_err();
        assert!(e.contains("10201 runs") && e.contains("10000"), "{e}");
        // A run that does not validate: its index and coordinates.
        let s = sweep(
            r#"{"name":"x","base":{"online_steps":5},"runs":[{"algo":"sac"},{"algo":"nope"}],"grid":{"seed":[0,1]}}"#,
        );
        let e = s.plan(&no_files).err().unwrap();
        assert!(
            e.starts_with("run 1 (algo=nope seed=0)") && e.contains("unknown algorithm"),
            "{e}"
        );
    }
}
