//! A run's spec — what a client asks for, through `gyro-server train`, `POST /api/runs`, gRPC
//! StartRun or a sweep — and its validation into a [`Plan`] with every default filled in.
//!
//! Defaults, in one table (everything else is [`TrainConfig::default`] and the algorithm's own
//! configuration defaults, listed by the registry):
//!
//! | field | default |
//! |---|---|
//! | `offline_steps` | [`DEFAULT_OFFLINE_STEPS`] with a dataset, 0 without |
//! | `online_steps` | 0 |
//! | `seed` | 0 |
//! | `env` | the dataset's environment, or the nominal model without one; the given fields override it |
//! | loop settings a preset implies | [`crate::algos::registry::AlgoConfig::loop_defaults`] (TD3's report preset: batch 150, warm-up 20 000 transitions), unless set |
//! | `dataset_episodes` | the preset's 1 000 episodes |
//! | `dataset_seed` | the run's seed |
//! | `actors` | `local` |
//!
//! Nothing is built here: the algorithm's settings are checked by configuring it (no networks),
//! the dataset by name (a preset, or a file the caller's resolver accepts), the environment
//! overrides by applying them to the nominal model.

use std::collections::BTreeMap;
use std::path::PathBuf;

use gyro_sim::EnvConfig;
use serde::{Deserialize, Deserializer, Serialize};
use serde_json::Value;

use crate::actors::ActorMode;
use crate::algos::registry::{self, Entry};
use crate::datagen::{self, DatasetSpec};
use crate::train::TrainConfig;

/// Offline updates when a dataset is given and `offline_steps` is not.
pub const DEFAULT_OFFLINE_STEPS: u64 = 10_000;
/// The setting that sizes a preset dataset (episodes of 110 steps).
pub const DATASET_EPISODES: &str = "dataset_episodes";
/// The setting that seeds a preset dataset's generation (default: the run's seed). One value for
/// every seed of a comparison gives all of them the same data, as `gyro-server dataset --seed`.
pub const DATASET_SEED: &str = "dataset_seed";
/// The setting that picks the online phase's experience: `local` (default) or `remote` (remote
/// actors push it; see [`crate::actors`]).
pub const ACTORS: &str = "actors";
/// Fields of [`TrainConfig`] that the spec sets itself, not through `settings`.
const SPEC_FIELDS: [&str; 3] = ["offline_steps", "online_steps", "seed"];
/// Most environments one run may step.
pub const MAX_NUM_ENVS: usize = 4096;

/// What a client asks for. Absent fields take the defaults above; [`plan`] returns it filled in.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSpec {
    pub algo: String,
    #[serde(default)]
    pub dataset: Option<String>,
    #[serde(default)]
    pub offline_steps: Option<u64>,
    #[serde(default)]
    pub online_steps: Option<u64>,
    #[serde(default)]
    pub seed: Option<u64>,
    /// KEY → VALUE, as `gyro-server train --set`: loop settings (the numeric fields of
    /// [`TrainConfig`]: `batch_size`, `num_envs`, `pretrain_steps`, …), `actors`,
    /// `dataset_episodes`, and the algorithm's settings. JSON numbers and booleans are accepted.
    #[serde(default, deserialize_with = "scalar_map")]
    pub settings: BTreeMap<String, String>,
    /// Fields of the environment configuration (`gyro_sim::EnvConfig`: `randomization`,
    /// `friction`, `disk_variation`, `inertia_scale`, `substeps`, …) that override the dataset's
    /// environment or the nominal model, for the online phase and every evaluation.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub env: Option<serde_json::Map<String, Value>>,
}

fn scalar_map<'de, D: Deserializer<'de>>(d: D) -> Result<BTreeMap<String, String>, D::Error> {
    use serde::de::Error;
    let raw: BTreeMap<String, Value> = BTreeMap::deserialize(d)?;
    raw.into_iter()
        .map(|(k, v)| match v {
            Value::String(s) => Ok((k, s)),
            Value::Number(n) => Ok((k, n.to_string())),
            Value::Bool(b) => Ok((k, b.to_string())),
            other => Err(D::Error::custom(format!(
                "setting `{k}` must be a string, number or boolean, got {other}"
            ))),
        })
        .collect()
}

/// Where the offline data comes from.
#[derive(Clone, Debug)]
pub enum DataChoice {
    None,
    Preset(Box<DatasetSpec>),
    File(PathBuf),
}

/// A validated spec: everything [`super::execute`] needs.
#[derive(Clone)]
pub struct Plan {
    /// The spec with every default filled in (what a run records).
    pub spec: RunSpec,
    pub algo: &'static Entry,
    /// The algorithm's validated configuration, as `run.json` records it.
    pub algo_config: Value,
    /// The loop's configuration; its `env` is completed by [`Plan::env_for`] once the dataset's
    /// environment is known.
    pub train: TrainConfig,
    pub data: DataChoice,
}

impl Plan {
    /// Updates the loop will make in all.
    pub fn total_steps(&self) -> u64 {
        self.train.offline_steps + self.train.online_steps * self.train.updates_per_step as u64
    }

    /// The environment of the online phase and the evaluations: `base` (the dataset's, or the
    /// nominal model) with the spec's overrides.
    pub fn env_for(&self, base: &EnvConfig) -> Result<EnvConfig, String> {
        apply_env(base, self.spec.env.as_ref())
    }

    /// The method label of this run in comparisons (algorithm, variant, features, randomization).
    pub fn label(&self) -> String {
        let mut label = self
            .algo
            .label(&self.algo_config)
            .unwrap_or_else(|_| self.algo.name.to_string());
        if let Ok(env) = self.env_for(&self.train.env) {
            if env.randomization != gyro_sim::config::Randomization::None {
                label = format!("{label} [{}]", env.randomization.name());
            }
        }
        label
    }
}

/// Lays `value` over `slot`: an object whose keys all name fields of the object in `slot` is
/// merged key by key (so `{"reward": {"k": 0.01}}` keeps the reward's other weights); anything
/// else replaces `slot` whole (a number, a preset name, an enum variant of another shape), and
/// the configuration's deserialization then says what is wrong with it.
fn merge_into(slot: &mut Value, value: &Value) {
    match (slot, value) {
        (Value::Object(fields), Value::Object(given))
            if given.keys().all(|k| fields.contains_key(k)) =>
        {
            for (k, v) in given {
                merge_into(fields.get_mut(k).expect("checked by the guard"), v);
            }
        }
        (slot, value) => *slot = value.clone(),
    }
}

/// `base` with the fields of `overrides` laid over it ([`merge_into`]), validated.
fn apply_env(
    base: &EnvConfig,
    overrides: Option<&serde_json::Map<String, Value>>,
) -> Result<EnvConfig, String> {
    let Some(overrides) = overrides else {
        return Ok(base.clone());
    };
    let mut json = serde_json::to_value(base).map_err(|e| format!("env: {e}"))?;
    let fields = json.as_object_mut().ok_or("env: not an object")?;
    for (k, v) in overrides {
        if !fields.contains_key(k) {
            let mut known: Vec<&str> = fields.keys().map(String::as_str).collect();
            known.sort_unstable();
            return Err(format!(
                "env: unknown field `{k}` (known: {})",
                known.join(", ")
            ));
        }
        merge_into(fields.get_mut(k).expect("checked above"), v);
    }
    let env: EnvConfig = serde_json::from_value(json).map_err(|e| format!("env: {e}"))?;
    env.validate().map_err(|e| format!("env: {e}"))?;
    Ok(env)
}

/// Sets a numeric field of the loop's configuration by name: the loop keys are the numeric
/// fields of [`TrainConfig`] (a new field is a new key) except those the spec sets itself.
/// Returns false when `key` is not a loop key.
fn set_loop_key(cfg: &mut TrainConfig, key: &str, value: &str) -> Result<bool, String> {
    let mut json = serde_json::to_value(&*cfg).map_err(|e| e.to_string())?;
    let Some(slot) = json.as_object_mut().and_then(|o| o.get_mut(key)) else {
        return Ok(false);
    };
    if SPEC_FIELDS.contains(&key) {
        return Err(format!("`{key}` is a field of the run spec, not a setting"));
    }
    if !slot.is_number() {
        return Ok(false);
    }
    let n: u64 = value
        .parse()
        .map_err(|_| format!("{key}: `{value}` is not a count"))?;
    *slot = Value::from(n);
    *cfg = serde_json::from_value(json).map_err(|e| format!("{key}: {e}"))?;
    Ok(true)
}

/// Validates `spec` and fills its defaults. `resolve_file` turns a dataset name that is not a
/// preset into a file (the CLI accepts paths; the service only names under its datasets folder).
/// Errors are messages for the client (INVALID_ARGUMENT / 400 / exit status 2).
pub fn plan(
    spec: &RunSpec,
    resolve_file: &dyn Fn(&str) -> Result<PathBuf, String>,
) -> Result<Plan, String> {
    let name = spec.algo.trim();
    if name.is_empty() {
        return Err(format!("algo is required (one of: {})", registry::names()));
    }
    let algo = registry::lookup(name).map_err(|e| e.to_string())?;
    let dataset = spec
        .dataset
        .as_deref()
        .map(str::trim)
        .filter(|d| !d.is_empty());
    let seed = spec.seed.unwrap_or(0);
    let offline_steps = spec.offline_steps.unwrap_or(if dataset.is_some() {
        DEFAULT_OFFLINE_STEPS
    } else {
        0
    });
    let online_steps = spec.online_steps.unwrap_or(0);
    let mut train = TrainConfig {
        offline_steps,
        online_steps,
        seed,
        ..TrainConfig::default()
    };
    let mut algo_settings = vec![];
    let mut loop_given = vec![];
    let mut episodes = None;
    let mut dataset_seed = None;
    for (k, v) in &spec.settings {
        let (k, v) = (k.trim(), v.trim());
        if k.is_empty() {
            return Err("a setting has an empty key".into());
        }
        if k == DATASET_EPISODES {
            let n: usize = v
                .parse()
                .map_err(|_| format!("{k}: `{v}` is not a count"))?;
            episodes = Some(n);
        } else if k == DATASET_SEED {
            let n: u64 = v
                .parse()
                .map_err(|_| format!("{k}: `{v}` is not a seed (a non-negative integer)"))?;
            dataset_seed = Some(n);
        } else if k == ACTORS {
            train.actors = ActorMode::parse(v).map_err(|e| e.to_string())?;
        } else if set_loop_key(&mut train, k, v)? {
            loop_given.push(k.to_string());
        } else {
            algo_settings.push((k.to_string(), v.to_string()));
        }
    }
    let algo_config = algo.configure(&algo_settings).map_err(|e| e.to_string())?;
    let facts = algo
        .facts(&algo_config, train.num_envs, train.batch_size)
        .map_err(|e| e.to_string())?;
    for (key, value) in facts.loop_defaults {
        if !loop_given.iter().any(|k| k == key) {
            set_loop_key(&mut train, key, &value.to_string())?;
        }
    }
    train.validate().map_err(|e| e.to_string())?;
    let data = match dataset {
        None if offline_steps > 0 => {
            return Err(format!(
                "offline_steps ({offline_steps}) needs a dataset (or set offline_steps to 0)"
            ))
        }
        None => DataChoice::None,
        Some(name) if datagen::PRESETS.contains(&name) => {
            let mut preset = datagen::preset(name).map_err(|e| e.to_string())?;
            preset.seed = dataset_seed.unwrap_or(seed);
            if let Some(n) = episodes {
                preset.episodes = n;
            }
            preset.validate().map_err(|e| format!("dataset: {e}"))?;
            DataChoice::Preset(Box::new(preset))
        }
        Some(name) => DataChoice::File(resolve_file(name)?),
    };
    if !matches!(data, DataChoice::Preset(_)) {
        for (given, key) in [
            (episodes.is_some(), DATASET_EPISODES),
            (dataset_seed.is_some(), DATASET_SEED),
        ] {
            if given {
                return Err(format!("{key} applies to preset datasets only"));
            }
        }
    }
    if online_steps > 0 && train.num_envs > MAX_NUM_ENVS {
        return Err(format!("num_envs must be at most {MAX_NUM_ENVS}"));
    }
    apply_env(&EnvConfig::default(), spec.env.as_ref())?;
    let filled = RunSpec {
        algo: name.to_string(),
        dataset: dataset.map(str::to_string),
        offline_steps: Some(offline_steps),
        online_steps: Some(online_steps),
        seed: Some(seed),
        settings: spec
            .settings
            .iter()
            .map(|(k, v)| (k.trim().to_string(), v.trim().to_string()))
            .collect(),
        env: spec.env.clone().filter(|e| !e.is_empty()),
    };
    Ok(Plan {
        spec: filled,
        algo,
        algo_config,
        train,
        data,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(json: &str) -> RunSpec {
        serde_json::from_str(json).unwrap()
    }

    fn no_files(name: &str) -> Result<PathBuf, String> {
        Err(format!(
            "dataset `{name}` is neither a preset nor a known file"
        ))
    }

    #[test]
    fn defaults_are_filled_and_settings_are_split() {
        let p = plan(
            &spec(
                r#"{"algo":"bc","dataset":"fl-noisy","settings":{"batch_size":16,"hidden":"16x2","dataset_episodes":"3"}}"#,
            ),
            &no_files,
        )
        .unwrap();
        assert_eq!(p.spec.offline_steps, Some(DEFAULT_OFFLINE_STEPS));
        assert_eq!(p.spec.online_steps, Some(0));
        assert_eq!(p.spec.seed, Some(0));
        assert_eq!(p.train.batch_size, 16);
        assert_eq!(p.algo_config["flow"]["hidden"], serde_json::json!([16, 16]));
        match &p.data {
            DataChoice::Preset(d) => assert_eq!(d.episodes, 3),
            other => panic!("{other:?}"),
        }
        assert_eq!(p.total_steps(), DEFAULT_OFFLINE_STEPS);
        let remote = plan(
            &spec(r#"{"algo":"bc","online_steps":3,"settings":{"actors":"remote"}}"#),
            &no_files,
        )
        .unwrap();
        assert_eq!(remote.train.actors, ActorMode::Remote);
        // Without a dataset there is no offline phase by default (the CLI and the service alike).
        let online = plan(&spec(r#"{"algo":"sac","online_steps":400}"#), &no_files).unwrap();
        assert_eq!(online.train.offline_steps, 0);
    }

    #[test]
    fn presets_imply_loop_settings_unless_given() {
        let p = plan(
            &spec(
                r#"{"algo":"td3","online_steps":10,"settings":{"preset":"report","num_envs":4}}"#,
            ),
            &no_files,
        )
        .unwrap();
        assert_eq!((p.train.batch_size, p.train.warmup_steps), (150, 5000));
        assert_eq!(p.label(), "td3-report");
        let given = plan(
            &spec(r#"{"algo":"td3","online_steps":10,"settings":{"preset":"report","batch_size":64}}"#),
            &no_files,
        )
        .unwrap();
        assert_eq!(
            (given.train.batch_size, given.train.warmup_steps),
            (64, 2500)
        );
    }

    #[test]
    fn the_environment_is_part_of_the_spec() {
        let p = plan(
            &spec(r#"{"algo":"sac","online_steps":10,"env":{"randomization":"report","friction":"table3"}}"#),
            &no_files,
        )
        .unwrap();
        let env = p.env_for(&EnvConfig::default()).unwrap();
        assert_eq!(env.randomization, gyro_sim::config::Randomization::Report);
        assert_eq!(p.label(), "sac [report]");
        // every field of the configuration is a key, the ones at their defaults included
        let noisy = plan(
            &spec(r#"{"algo":"sac","online_steps":10,"env":{"actuator_noise":0.05}}"#),
            &no_files,
        )
        .and_then(|p| p.env_for(&EnvConfig::default()))
        .unwrap();
        assert_eq!(noisy.actuator_noise, 0.05);
        let e = plan(
            &spec(r#"{"algo":"sac","online_steps":1,"env":{"gravity":1}}"#),
            &no_files,
        )
        .err()
        .unwrap();
        assert!(e.contains("gravity") && e.contains("randomization"), "{e}");
        let e = plan(
            &spec(r#"{"algo":"sac","online_steps":1,"env":{"randomization":"most"}}"#),
            &no_files,
        )
        .err()
        .unwrap();
        assert!(e.contains("most"), "{e}");
        let e = plan(
            &spec(r#"{"algo":"sac","online_steps":1,"env":{"substeps":0}}"#),
            &no_files,
        )
        .err()
        .unwrap();
        assert!(e.contains("substeps"), "{e}");
    }

    /// A nested object overrides only the fields it names; a field it does not know, or a value of
    /// another shape, replaces the whole and is judged by the configuration's own parser.
    #[test]
    fn nested_environment_fields_merge() {
        let env = |json: &str| {
            plan(&spec(json), &no_files).and_then(|p| p.env_for(&EnvConfig::default()))
        };
        let e = env(r#"{"algo":"sac","online_steps":1,"env":{"reward":{"k":0.01},"reset":{"omega_rpm":{"lo":200,"hi":200}}}}"#)
            .unwrap();
        let nominal = EnvConfig::default();
        assert_eq!(e.reward.k, 0.01);
        assert_eq!(
            gyro_sim::reward::RewardConfig {
                k: nominal.reward.k,
                ..e.reward
            },
            nominal.reward
        );
        assert_eq!((e.reset.omega_rpm.lo, e.reset.omega_rpm.hi), (200.0, 200.0));
        assert_eq!(e.reset.theta, nominal.reset.theta);
        let bad = env(r#"{"algo":"sac","online_steps":1,"env":{"reward":{"kk":0.01}}}"#)
            .err()
            .unwrap();
        assert!(bad.contains("reward") || bad.contains("kind"), "{bad}");
        let bad = env(r#"{"algo":"sac","online_steps":1,"env":{"reward":{"k":-1}}}"#)
            .err()
            .unwrap();
        assert!(bad.contains('k'), "{bad}");
    }

    #[test]
    fn bad_specs_are_messages() {
        let cases = [
            (r#"{"algo":""}"#, "algo is required"),
            // The algorithm is checked first: its name, not "nothing to do".
            (r#"{"algo":"nope"}"#, "unknown algorithm `nope`"),
            (r#"{"algo":"nope","online_steps":5}"#, "trqam"),
            (
                r#"{"algo":"bc","online_steps":5,"settings":{"frobnicate":"1"}}"#,
                "frobnicate",
            ),
            (
                r#"{"algo":"bc","online_steps":5,"settings":{"batch_size":"x"}}"#,
                "batch_size",
            ),
            (
                r#"{"algo":"bc","online_steps":5,"settings":{"seed":"3"}}"#,
                "spec",
            ),
            (r#"{"algo":"bc","offline_steps":5}"#, "needs a dataset"),
            (
                r#"{"algo":"bc","dataset":"missing.safetensors"}"#,
                "neither a preset",
            ),
            (r#"{"algo":"bc"}"#, "nothing to do"),
            (
                r#"{"algo":"bc","online_steps":5,"settings":{"actors":"elsewhere"}}"#,
                "neither `local`",
            ),
            (
                r#"{"algo":"bc","dataset":"fl-noisy","offline_steps":5,"settings":{"actors":"remote"}}"#,
                "online_steps > 0",
            ),
            (
                r#"{"algo":"bc","online_steps":5,"settings":{"dataset_episodes":"2"}}"#,
                "preset",
            ),
            (
                r#"{"algo":"sac","online_steps":5,"settings":{"tau":"7"}}"#,
                "tau",
            ),
        ];
        for (json, needle) in cases {
            let e = plan(&spec(json), &no_files).err().unwrap();
            assert!(e.contains(needle), "{json}: {e}");
        }
        assert!(serde_json::from_str::<RunSpec>(r#"{"algo":"bc","typo":1}"#).is_err());
        assert!(serde_json::from_str::<RunSpec>(r#"{"algo":"bc","settings":{"a":[1]}}"#).is_err());
    }
}
