//! The offline dataset format (spec §4): one safetensors file that Python, numpy or any
//! safetensors reader opens without this crate, loaded back with full validation.
//!
//! # Format (version 1)
//! | tensor | dtype | shape |
//! |---|---|---|
//! | `observations` | F32 | `[N, 9]` |
//! | `actions` | F32 | `[N, 2]` (normalized, volts / 10) |
//! | `rewards` | F32 | `[N]` |
//! | `next_observations` | F32 | `[N, 9]` |
//! | `terminals` | U8 (0/1) | `[N]` |
//! | `truncations` | U8 (0/1) | `[N]` (time limit: not terminal) |
//!
//! Flags are written as U8; BOOL and F32 0.0/1.0 flags are accepted on load, so datasets written by
//! other tools (D4RL-style float flags) load too. The header's `__metadata__` map holds strings:
//! `format` = `gyro-dataset`, `format_version` = `1`, `env_config` (the simulator's `EnvConfig` as
//! JSON), `generating_policy`, `seed` and `episodes` (decimal; strings because JSON numbers lose
//! u64 precision), and any further keys, kept as they are.
//!
//! In Python: `safetensors.numpy.load_file(p)` gives the arrays and
//! `safetensors.safe_open(p, "np").metadata()` the metadata.
//!
//! Loading rejects, with an error naming the file and the tensor: a truncated or malformed file, a
//! missing tensor, a wrong dtype or shape, columns of different lengths, NaN or infinite values,
//! flags other than 0/1, and missing or invalid metadata. Writing is atomic.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use gyro_sim::{EnvConfig, ACT_DIM, OBS_DIM};
use serde::{Deserialize, Serialize};

use crate::error::{ensure, Result};
use crate::io::{bad_file, f32_view, u8_view, write_safetensors, StContent, StFile};
use crate::transitions::{TransitionColumns, TransitionsRef};

/// Version written by [`Dataset::save`] and the only one [`Dataset::load`] accepts.
pub const DATASET_FORMAT_VERSION: u32 = 1;

const RESERVED: [&str; 6] = [
    "format",
    "format_version",
    "env_config",
    "generating_policy",
    "seed",
    "episodes",
];

/// What a dataset says about where it came from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetMeta {
    pub env_config: EnvConfig,
    /// "fl-expert", "fl-noisy(σ=0.3)", "random", "trqam@step 20000", …
    pub generating_policy: String,
    pub seed: u64,
    pub episodes: u64,
    pub format_version: u32,
    /// Further metadata entries (description, tool versions…), kept verbatim.
    pub extra: BTreeMap<String, String>,
}

impl DatasetMeta {
    pub fn new(
        env_config: EnvConfig,
        generating_policy: &str,
        seed: u64,
        episodes: u64,
    ) -> DatasetMeta {
        DatasetMeta {
            env_config,
            generating_policy: generating_policy.to_string(),
            seed,
            episodes,
            format_version: DATASET_FORMAT_VERSION,
            extra: BTreeMap::new(),
        }
    }
}

/// Transitions and their provenance.
#[derive(Clone, Debug, PartialEq)]
pub struct Dataset {
    pub meta: DatasetMeta,
    columns: TransitionColumns,
}

impl Dataset {
    /// A dataset from validated columns.
    pub fn new(meta: DatasetMeta, columns: TransitionColumns) -> Result<Dataset> {
        columns.view().validate()?;
        meta.env_config
            .validate()
            .map_err(|e| crate::error::invalid(format!("dataset env_config: {e}")))?;
        ensure!(
            !meta.extra.keys().any(|k| RESERVED.contains(&k.as_str())),
            "extra metadata may not reuse the reserved keys {RESERVED:?}"
        );
        Ok(Dataset { meta, columns })
    }

    pub fn len(&self) -> usize {
        self.columns.len()
    }

    pub fn is_empty(&self) -> bool {
        self.columns.is_empty()
    }

    pub fn transitions(&self) -> TransitionsRef<'_> {
        self.columns.view()
    }

    pub fn columns(&self) -> &TransitionColumns {
        &self.columns
    }

    /// Appends validated transitions (e.g. from [`TransitionColumns::from_env_step`]).
    pub fn extend(&mut self, t: TransitionsRef<'_>) -> Result<()> {
        self.columns.extend(t)
    }

    fn metadata(&self) -> Result<HashMap<String, String>> {
        let m = &self.meta;
        let env = serde_json::to_string(&m.env_config)
            .map_err(|e| crate::error::invalid(format!("serializing env_config: {e}")))?;
        let mut out: HashMap<String, String> = m.extra.clone().into_iter().collect();
        out.insert("format".into(), "gyro-dataset".into());
        out.insert("format_version".into(), DATASET_FORMAT_VERSION.to_string());
        out.insert("env_config".into(), env);
        out.insert("generating_policy".into(), m.generating_policy.clone());
        out.insert("seed".into(), m.seed.to_string());
        out.insert("episodes".into(), m.episodes.to_string());
        Ok(out)
    }

    /// Writes the dataset atomically in the format of the module documentation.
    pub fn save(&self, path: &Path) -> Result<()> {
        let c = &self.columns;
        let n = c.len();
        let tensors = vec![
            (
                "observations".to_string(),
                f32_view(&c.observations, vec![n, OBS_DIM])?,
            ),
            (
                "actions".to_string(),
                f32_view(&c.actions, vec![n, ACT_DIM])?,
            ),
            ("rewards".to_string(), f32_view(&c.rewards, vec![n])?),
            (
                "next_observations".to_string(),
                f32_view(&c.next_observations, vec![n, OBS_DIM])?,
            ),
            ("terminals".to_string(), u8_view(&c.terminals, vec![n])?),
            ("truncations".to_string(), u8_view(&c.truncations, vec![n])?),
        ];
        write_safetensors(path, tensors, self.metadata()?)
    }

    /// Reads and validates a dataset file.
    pub fn load(path: &Path) -> Result<Dataset> {
        let file = StFile::read(path)?;
        let ds = Self::from_content(&file.parse()?)?;
        tracing::debug!(path = %path.display(), transitions = ds.len(), policy = %ds.meta.generating_policy, "dataset loaded");
        Ok(ds)
    }

    /// Parses and validates a dataset held in memory (`origin` names it in errors).
    pub fn from_bytes(bytes: Vec<u8>, origin: &Path) -> Result<Dataset> {
        let file = StFile::from_bytes(bytes, origin);
        Self::from_content(&file.parse()?)
    }

    fn from_content(c: &StContent<'_>) -> Result<Dataset> {
        let path = c.path;
        let format = c.meta("format")?;
        if format != "gyro-dataset" {
            return Err(bad_file(
                path,
                format!("not a gyro dataset (format {format:?})"),
            ));
        }
        let version: u32 = c.meta_parse("format_version")?;
        if version != DATASET_FORMAT_VERSION {
            return Err(bad_file(
                path,
                format!("dataset format version {version} is not supported (this build reads {DATASET_FORMAT_VERSION})"),
            ));
        }
        let env_config: EnvConfig = serde_json::from_str(c.meta("env_config")?).map_err(|e| {
            bad_file(
                path,
                format!("metadata `env_config` is not a valid EnvConfig: {e}"),
            )
        })?;
        env_config
            .validate()
            .map_err(|e| bad_file(path, format!("metadata `env_config`: {e}")))?;
        let meta = DatasetMeta {
            env_config,
            generating_policy: c.meta("generating_policy")?.to_string(),
            seed: c.meta_parse("seed")?,
            episodes: c.meta_parse("episodes")?,
            format_version: version,
            extra: c
                .metadata
                .iter()
                .filter(|(k, _)| !RESERVED.contains(&k.as_str()))
                .map(|(k, v)| (k.clone(), v.clone()))
                .collect(),
        };
        // N from the rewards; every other column must agree with it.
        let (rewards, shape) = c.f32_column("rewards", &[None])?;
        let n = shape[0];
        let (observations, _) = c.f32_column("observations", &[Some(n), Some(OBS_DIM)])?;
        let (actions, _) = c.f32_column("actions", &[Some(n), Some(ACT_DIM)])?;
        let (next_observations, _) =
            c.f32_column("next_observations", &[Some(n), Some(OBS_DIM)])?;
        let terminals = c.flag_column("terminals", n)?;
        let truncations = c.flag_column("truncations", n)?;
        let columns = TransitionColumns {
            observations,
            actions,
            rewards,
            next_observations,
            terminals,
            truncations,
        };
        Dataset::new(meta, columns).map_err(|e| bad_file(path, e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::seeded;
    use crate::transitions::tests::random_columns;
    use safetensors::tensor::{Dtype, TensorView};

    fn sample(n: usize) -> Dataset {
        let mut meta = DatasetMeta::new(
            EnvConfig {
                episode_steps: 123,
                ..EnvConfig::default()
            },
            "fl-noisy",
            u64::MAX - 1,
            7,
        );
        meta.extra.insert("description".into(), "test".into());
        Dataset::new(meta, random_columns(n, &mut seeded(n as u64))).unwrap()
    }

    /// Writes a file with the dataset's tensors, letting a test replace one tensor or metadata entry.
    fn write_variant(
        path: &Path,
        ds: &Dataset,
        replace: Option<(&str, Dtype, Vec<usize>, Vec<u8>)>,
        meta_edit: impl FnOnce(&mut HashMap<String, String>),
    ) {
        let c = ds.columns();
        let n = c.len();
        let bytes = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let mut parts: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = vec![
            (
                "observations".into(),
                Dtype::F32,
                vec![n, 9],
                bytes(&c.observations),
            ),
            ("actions".into(), Dtype::F32, vec![n, 2], bytes(&c.actions)),
            ("rewards".into(), Dtype::F32, vec![n], bytes(&c.rewards)),
            (
                "next_observations".into(),
                Dtype::F32,
                vec![n, 9],
                bytes(&c.next_observations),
            ),
            ("terminals".into(), Dtype::U8, vec![n], c.terminals.clone()),
            (
                "truncations".into(),
                Dtype::U8,
                vec![n],
                c.truncations.clone(),
            ),
        ];
        if let Some((name, dt, shape, data)) = replace {
            let p = parts.iter_mut().find(|p| p.0 == name).unwrap();
            *p = (name.to_string(), dt, shape, data);
        }
        let mut meta = ds.metadata().unwrap();
        meta_edit(&mut meta);
        let views: Vec<(String, TensorView)> = parts
            .iter()
            .map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap()))
            .collect();
        write_safetensors(path, views, meta).unwrap();
    }

    #[test]
    fn round_trip_keeps_everything() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("d.safetensors");
        let ds = sample(33);
        ds.save(&path).unwrap();
        let back = Dataset::load(&path).unwrap();
        assert_eq!(back, ds);
        assert_eq!(back.meta.seed, u64::MAX - 1);
        assert_eq!(back.meta.env_config.episode_steps, 123);
        assert_eq!(
            back.meta.extra.get("description").map(String::as_str),
            Some("test")
        );
        // no temporary files left behind
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
        // the empty dataset is valid too
        let empty = Dataset::new(
            DatasetMeta::new(EnvConfig::default(), "none", 0, 0),
            TransitionColumns::default(),
        )
        .unwrap();
        empty.save(&path).unwrap();
        assert!(Dataset::load(&path).unwrap().is_empty());
    }

    #[test]
    fn foreign_flag_dtypes_are_accepted() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.safetensors");
        let ds = sample(5);
        let f: Vec<u8> = ds
            .columns()
            .terminals
            .iter()
            .flat_map(|&t| (t as f32).to_le_bytes())
            .collect();
        write_variant(
            &path,
            &ds,
            Some(("terminals", Dtype::F32, vec![5], f)),
            |_| {},
        );
        assert_eq!(
            Dataset::load(&path).unwrap().columns().terminals,
            ds.columns().terminals
        );
        let b = ds.columns().truncations.clone();
        write_variant(
            &path,
            &ds,
            Some(("truncations", Dtype::BOOL, vec![5], b)),
            |_| {},
        );
        assert_eq!(Dataset::load(&path).unwrap(), ds);
    }

    fn load_err(path: &Path) -> String {
        let e = Dataset::load(path).unwrap_err().to_string();
        assert!(
            e.contains(&path.display().to_string()),
            "error does not name the file: {e}"
        );
        e
    }

    #[test]
    fn every_bad_input_is_an_error_naming_the_problem() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.safetensors");
        let ds = sample(6);
        let f32b = |v: Vec<f32>| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();

        // wrong shape
        write_variant(
            &path,
            &ds,
            Some(("observations", Dtype::F32, vec![6, 8], f32b(vec![0.0; 48]))),
            |_| {},
        );
        let e = load_err(&path);
        assert!(e.contains("observations") && e.contains("shape"), "{e}");
        // mismatched lengths
        write_variant(
            &path,
            &ds,
            Some(("actions", Dtype::F32, vec![5, 2], f32b(vec![0.0; 10]))),
            |_| {},
        );
        assert!(load_err(&path).contains("actions"));
        // NaN reward
        let mut r = ds.columns().rewards.clone();
        r[4] = f32::NAN;
        write_variant(
            &path,
            &ds,
            Some(("rewards", Dtype::F32, vec![6], f32b(r))),
            |_| {},
        );
        let e = load_err(&path);
        assert!(e.contains("rewards") && e.contains("non-finite"), "{e}");
        // infinite next observation
        let mut o = ds.columns().next_observations.clone();
        o[17] = f32::NEG_INFINITY;
        write_variant(
            &path,
            &ds,
            Some(("next_observations", Dtype::F32, vec![6, 9], f32b(o))),
            |_| {},
        );
        assert!(load_err(&path).contains("next_observations"));
        // wrong dtype
        write_variant(
            &path,
            &ds,
            Some(("rewards", Dtype::F64, vec![6], vec![0; 48])),
            |_| {},
        );
        assert!(load_err(&path).contains("dtype"));
        // flag out of range
        write_variant(
            &path,
            &ds,
            Some(("terminals", Dtype::U8, vec![6], vec![0, 0, 2, 0, 0, 0])),
            |_| {},
        );
        assert!(load_err(&path).contains("terminals"));
        // missing metadata, bad metadata, unknown version, foreign format
        write_variant(&path, &ds, None, |m| {
            m.remove("seed");
        });
        assert!(load_err(&path).contains("seed"));
        write_variant(&path, &ds, None, |m| {
            m.insert("env_config".into(), "{\"substeps\": \"four\"}".into());
        });
        assert!(load_err(&path).contains("env_config"));
        write_variant(&path, &ds, None, |m| {
            m.insert("episodes".into(), "-3".into());
        });
        assert!(load_err(&path).contains("episodes"));
        write_variant(&path, &ds, None, |m| {
            m.insert("format_version".into(), "2".into());
        });
        assert!(load_err(&path).contains("version"));
        write_variant(&path, &ds, None, |m| {
            m.insert("format".into(), "gyro-replay".into());
        });
        assert!(load_err(&path).contains("format"));

        // truncated file, garbage, missing file
        ds.save(&path).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        for cut in [bytes.len() - 1, bytes.len() / 2, 12, 3, 0] {
            std::fs::write(&path, &bytes[..cut]).unwrap();
            load_err(&path);
        }
        std::fs::write(&path, b"not a safetensors file at all, just text").unwrap();
        load_err(&path);
        assert!(Dataset::load(&dir.path().join("absent.safetensors")).is_err());
        assert!(Dataset::from_bytes(bytes[..40].to_vec(), Path::new("mem")).is_err());
        assert!(Dataset::from_bytes(bytes, Path::new("mem")).is_ok());
    }

    #[test]
    fn invalid_datasets_cannot_be_built() {
        let mut cols = random_columns(3, &mut seeded(1));
        cols.actions[0] = f32::NAN;
        assert!(Dataset::new(DatasetMeta::new(EnvConfig::default(), "p", 0, 1), cols).is_err());
        let mut meta = DatasetMeta::new(EnvConfig::default(), "p", 0, 1);
        meta.extra.insert("seed".into(), "1".into());
        assert!(Dataset::new(meta, TransitionColumns::default()).is_err());
        let bad_env = EnvConfig {
            substeps: 0,
            ..EnvConfig::default()
        };
        assert!(Dataset::new(
            DatasetMeta::new(bad_env, "p", 0, 1),
            TransitionColumns::default()
        )
        .is_err());
    }
}
