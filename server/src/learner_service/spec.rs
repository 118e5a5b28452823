//! A run's spec and its validation into a training plan.
//!
//! Everything a client sends is checked here, before any run exists: the algorithm and its
//! settings (by building it), the loop settings, the dataset and the budget. The same function
//! prepares the run again in its thread (and after a restart), so what was accepted is what runs.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use gyro_learner::actors::ActorMode;
use gyro_learner::datagen::{self, DatasetSpec};
use gyro_learner::train::TrainConfig;
use serde::{Deserialize, Deserializer, Serialize};

/// Offline updates when a dataset is given and `offline_steps` is not.
pub const DEFAULT_OFFLINE_STEPS: u64 = 10_000;
/// The setting that sizes a preset dataset (episodes of 110 steps).
pub const DATASET_EPISODES: &str = "dataset_episodes";
/// The setting that picks the online phase's experience: `local` (default) or `remote` (remote
/// actors push it; see `gyro_learner::actors`).
pub const ACTORS: &str = "actors";
/// Spec fields that are not settings (TrainConfig fields set from the spec itself).
const SPEC_FIELDS: [&str; 3] = ["offline_steps", "online_steps", "seed"];

/// What a client asks for. Absent fields take defaults; [`plan`] returns the spec filled in.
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
    /// KEY → VALUE, as `gyro-server train --set`; JSON numbers and booleans are accepted too.
    #[serde(default, deserialize_with = "scalar_map")]
    pub settings: BTreeMap<String, String>,
}

fn scalar_map<'de, D: Deserializer<'de>>(d: D) -> Result<BTreeMap<String, String>, D::Error> {
    use serde::de::Error;
    let raw: BTreeMap<String, serde_json::Value> = BTreeMap::deserialize(d)?;
    raw.into_iter()
        .map(|(k, v)| match v {
            serde_json::Value::String(s) => Ok((k, s)),
            serde_json::Value::Number(n) => Ok((k, n.to_string())),
            serde_json::Value::Bool(b) => Ok((k, b.to_string())),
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

/// A validated spec: what the run thread needs to build the algorithm and the trainer.
#[derive(Clone, Debug)]
pub struct Plan {
    /// The spec with every default filled in (what the store keeps).
    pub spec: RunSpec,
    pub train: TrainConfig,
    /// Settings for `build_algorithm` (the loop's and the dataset's removed).
    pub algo_settings: Vec<(String, String)>,
    pub data: DataChoice,
}

impl Plan {
    /// Updates the loop will make in all.
    pub fn total_steps(&self) -> u64 {
        self.train.offline_steps + self.train.online_steps * self.train.updates_per_step as u64
    }
}

/// Sets a numeric field of the training loop's configuration by name. The loop keys are the
/// numeric fields of [`TrainConfig`] (so a new field is a new key) except those set from the spec.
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
    *slot = serde_json::Value::from(n);
    *cfg = serde_json::from_value(json).map_err(|e| format!("{key}: {e}"))?;
    Ok(true)
}

/// A dataset file name under `DATA/datasets/`: plain names only, so a client cannot make the
/// server read any other file.
fn dataset_file(data_dir: &Path, name: &str) -> Result<PathBuf, String> {
    let plain = !name.is_empty()
        && !name.starts_with('.')
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'));
    let known = || {
        format!(
            "dataset `{name}` is neither a preset ({}) nor a file in the server's datasets folder",
            datagen::PRESETS.join(", ")
        )
    };
    if !plain {
        return Err(known());
    }
    let path = data_dir.join("datasets").join(name);
    if path.is_file() {
        Ok(path)
    } else {
        Err(known())
    }
}

/// Validates `spec` and fills its defaults; builds the algorithm once to check its settings.
/// Errors are messages for the client (INVALID_ARGUMENT / 400).
pub fn plan(spec: &RunSpec, data_dir: &Path) -> Result<Plan, String> {
    let algo = spec.algo.trim();
    if algo.is_empty() {
        return Err("algo is required (e.g. \"bc\")".into());
    }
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
    let mut episodes = None;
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
        } else if k == ACTORS {
            train.actors = ActorMode::parse(v).map_err(|e| e.to_string())?;
        } else if !set_loop_key(&mut train, k, v)? {
            algo_settings.push((k.to_string(), v.to_string()));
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
            preset.seed = seed;
            if let Some(n) = episodes {
                preset.episodes = n;
            }
            preset.validate().map_err(|e| format!("dataset: {e}"))?;
            DataChoice::Preset(Box::new(preset))
        }
        Some(name) => DataChoice::File(dataset_file(data_dir, name)?),
    };
    if episodes.is_some() && !matches!(data, DataChoice::Preset(_)) {
        return Err(format!(
            "{DATASET_EPISODES} applies to preset datasets only"
        ));
    }
    if online_steps > 0 && train.num_envs > 4096 {
        return Err("num_envs must be at most 4096 on this server".into());
    }
    crate::commands::train::build_algorithm(algo, &algo_settings, seed)
        .map_err(|e| format!("{e:#}"))?;
    let filled = RunSpec {
        algo: algo.to_string(),
        dataset: dataset.map(str::to_string),
        offline_steps: Some(offline_steps),
        online_steps: Some(online_steps),
        seed: Some(seed),
        settings: spec
            .settings
            .iter()
            .map(|(k, v)| (k.trim().to_string(), v.trim().to_string()))
            .collect(),
    };
    Ok(Plan {
        spec: filled,
        train,
        algo_settings,
        data,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(json: &str) -> RunSpec {
        serde_json::from_str(json).unwrap()
    }

    fn tmp() -> PathBuf {
        std::env::temp_dir()
    }

    #[test]
    fn defaults_are_filled_and_settings_are_split() {
        let p = plan(
            &spec(
                r#"{"algo":"bc","dataset":"fl-noisy","settings":{"batch_size":16,"hidden":"16x2","dataset_episodes":"3"}}"#,
            ),
            &tmp(),
        )
        .unwrap();
        assert_eq!(p.spec.offline_steps, Some(DEFAULT_OFFLINE_STEPS));
        assert_eq!(p.spec.online_steps, Some(0));
        assert_eq!(p.spec.seed, Some(0));
        assert_eq!(p.train.batch_size, 16);
        assert_eq!(p.algo_settings, vec![("hidden".into(), "16x2".into())]);
        match &p.data {
            DataChoice::Preset(d) => assert_eq!(d.episodes, 3),
            other => panic!("{other:?}"),
        }
        assert_eq!(p.total_steps(), DEFAULT_OFFLINE_STEPS);
        let remote = plan(
            &spec(r#"{"algo":"bc","online_steps":3,"settings":{"actors":"remote"}}"#),
            &tmp(),
        )
        .unwrap();
        assert_eq!(remote.train.actors, ActorMode::Remote);
        assert!(remote.algo_settings.is_empty());
    }

    #[test]
    fn bad_specs_are_messages() {
        let cases = [
            (r#"{"algo":""}"#, "algo is required"),
            (r#"{"algo":"nope","online_steps":5}"#, "nope"),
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
                r#"{"algo":"bc","dataset":"../etc/passwd"}"#,
                "neither a preset",
            ),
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
        ];
        for (json, needle) in cases {
            let e = plan(&spec(json), &tmp()).unwrap_err();
            assert!(e.contains(needle), "{json}: {e}");
        }
        assert!(serde_json::from_str::<RunSpec>(r#"{"algo":"bc","typo":1}"#).is_err());
        assert!(serde_json::from_str::<RunSpec>(r#"{"algo":"bc","settings":{"a":[1]}}"#).is_err());
    }
}
