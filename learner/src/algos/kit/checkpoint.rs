//! The checkpoint state file (`state.json`: algorithm, configuration text, counters) and exact
//! f64 values in JSON.

use std::fs;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::Serialize;
use serde_json::Value;

use crate::error::{invalid, LearnerError, Result};

/// An agent's configuration as its checkpoints record it: its serialized text, and how to read a
/// text recorded by an earlier version of the configuration.
///
/// A checkpoint continues exactly the run that wrote it, so its configuration must be this
/// agent's. The text is compared verbatim first. A text recorded before a field existed lacks
/// it; read as today's configuration (every configuration is `#[serde(default)]`), the missing
/// field takes its default, which is what that run used, and the text written again is compared.
/// A recorded field today's configuration no longer has is a mismatch, never dropped.
#[derive(Clone, Debug)]
pub struct ConfigRecord {
    text: String,
    /// The recorded text as today's configuration writes it, where it reads as one.
    rewrite: fn(&str) -> Option<String>,
}

impl ConfigRecord {
    /// The record of `config` (`what` names it in errors).
    pub fn of<C: Serialize + DeserializeOwned>(config: &C, what: &str) -> Result<ConfigRecord> {
        let text = serde_json::to_string(config)
            .map_err(|e| invalid(format!("serializing the {what} configuration: {e}")))?;
        Ok(ConfigRecord {
            text,
            rewrite: rewrite_as::<C>,
        })
    }

    /// The serialized configuration.
    pub fn text(&self) -> &str {
        &self.text
    }

    /// Whether a checkpoint that recorded `saved` was written with this configuration.
    pub fn matches(&self, saved: &str) -> bool {
        saved == self.text || (self.rewrite)(saved).is_some_and(|now| now == self.text)
    }
}

/// `saved` read as a `C` and written again, if that reads every field of it. floats survive
/// the round trip exactly (serde_json's `float_roundtrip`, on in this workspace).
fn rewrite_as<C: Serialize + DeserializeOwned>(saved: &str) -> Option<String> {
    let recorded: Value = serde_json::from_str(saved).ok()?;
    let config: C = serde_json::from_value(recorded.clone()).ok()?;
    let now = serde_json::to_value(&config).ok()?;
    keeps_every_field(&recorded, &now).then(|| serde_json::to_string(&config).ok())?
}

/// Whether every object key of `recorded` (at every depth) is in `now`.
fn keeps_every_field(recorded: &Value, now: &Value) -> bool {
    match (recorded, now) {
        (Value::Object(was), Value::Object(is)) => was
            .iter()
            .all(|(k, v)| is.get(k).is_some_and(|n| keeps_every_field(v, n))),
        (Value::Object(_), _) => false,
        _ => true,
    }
}

/// `state.json` of a checkpoint: the algorithm's name, its configuration (a [`ConfigRecord`]'s
/// text, which must match the loading agent's) and the algorithm's counters and scalars.
pub struct StateFile {
    path: PathBuf,
    pub fields: serde_json::Map<String, Value>,
}

impl StateFile {
    /// A new state for `algorithm` with `config`, to add fields to and [`StateFile::write`].
    pub fn new(dir: &Path, algorithm: &str, config: &ConfigRecord) -> StateFile {
        let mut fields = serde_json::Map::new();
        fields.insert("algorithm".into(), Value::from(algorithm));
        fields.insert("config_json".into(), Value::from(config.text()));
        StateFile {
            path: dir.join("state.json"),
            fields,
        }
    }

    pub fn write(self) -> Result<()> {
        let text = serde_json::to_string_pretty(&Value::Object(self.fields))
            .map_err(|e| invalid(format!("serializing the agent state: {e}")))?;
        let path = self.path;
        fs::write(&path, text).map_err(|source| LearnerError::Io { path, source })
    }

    /// Reads `dir/state.json`, checking that it is `algorithm`'s with `config`.
    pub fn read(dir: &Path, algorithm: &str, config: &ConfigRecord) -> Result<StateFile> {
        let path = dir.join("state.json");
        let text = fs::read_to_string(&path).map_err(|source| LearnerError::Io {
            path: path.clone(),
            source,
        })?;
        let file = StateFile {
            fields: match serde_json::from_str(&text) {
                Ok(Value::Object(fields)) => fields,
                Ok(_) => serde_json::Map::new(),
                Err(e) => {
                    return Err(LearnerError::BadFile {
                        path,
                        message: e.to_string(),
                    })
                }
            },
            path,
        };
        let name = file.text("algorithm");
        if name != algorithm {
            return Err(file.bad(format!("checkpoint of `{name}`, not `{algorithm}`")));
        }
        let saved = file.text("config_json");
        if !config.matches(saved) {
            return Err(file.bad(format!(
                "checkpoint configuration {saved} differs from this agent's {}",
                config.text()
            )));
        }
        Ok(file)
    }

    fn text(&self, key: &str) -> &str {
        self.fields.get(key).and_then(Value::as_str).unwrap_or("")
    }

    /// An error about this file.
    pub fn bad(&self, message: String) -> LearnerError {
        LearnerError::BadFile {
            path: self.path.clone(),
            message,
        }
    }

    /// The counter `key`.
    pub fn count(&self, key: &str) -> Result<u64> {
        self.fields
            .get(key)
            .and_then(Value::as_u64)
            .ok_or_else(|| self.bad(format!("`{key}` is missing or not a count")))
    }

    /// The exact f64 `key` (written with [`f64_to_json`]).
    pub fn scalar(&self, key: &str) -> Result<f64> {
        f64_from_json(&self.fields, key).map_err(|e| self.bad(e.to_string()))
    }
}

/// Writes `state.json` with the algorithm's counters.
pub fn write_state(
    dir: &Path,
    algorithm: &str,
    config: &ConfigRecord,
    counters: &[(&str, u64)],
) -> Result<()> {
    let mut state = StateFile::new(dir, algorithm, config);
    for (k, v) in counters {
        state.fields.insert((*k).into(), Value::from(*v));
    }
    state.write()
}

/// Reads what [`write_state`] wrote, checking the name and configuration; returns the counters.
pub fn read_state(
    dir: &Path,
    algorithm: &str,
    config: &ConfigRecord,
    counters: &[&str],
) -> Result<Vec<u64>> {
    let state = StateFile::read(dir, algorithm, config)?;
    counters.iter().map(|k| state.count(k)).collect()
}

/// An f64 stored exactly in JSON (its bit pattern as a hex string next to the readable value).
pub fn f64_to_json(x: f64) -> Value {
    serde_json::json!({ "value": if x.is_finite() { Value::from(x) } else { Value::Null }, "bits": format!("{:016x}", x.to_bits()) })
}

pub fn f64_from_json(state: &serde_json::Map<String, Value>, key: &str) -> Result<f64> {
    let bits = state
        .get(key)
        .and_then(|v| v.get("bits"))
        .and_then(Value::as_str)
        .ok_or_else(|| invalid(format!("agent state lacks `{key}`")))?;
    u64::from_str_radix(bits, 16)
        .map(f64::from_bits)
        .map_err(|e| invalid(format!("agent state `{key}`: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
    #[serde(default)]
    struct Inner {
        lr: f64,
        added: bool,
    }

    #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
    #[serde(default)]
    struct Config {
        hidden: Vec<usize>,
        tau: f64,
        inner: Inner,
        smoothness: f64,
    }

    impl Default for Inner {
        fn default() -> Self {
            Inner {
                lr: 3e-4,
                added: false,
            }
        }
    }

    impl Default for Config {
        fn default() -> Self {
            Config {
                hidden: vec![64, 64],
                tau: 0.005,
                inner: Inner::default(),
                smoothness: 0.0,
            }
        }
    }

    fn record(c: &Config) -> ConfigRecord {
        ConfigRecord::of(c, "test").unwrap()
    }

    /// An earlier version's text (without the fields added since, at any depth) matches the
    /// configuration that has them at their defaults, and nothing else.
    #[test]
    fn a_record_without_later_fields_matches_their_defaults_only() {
        let old = r#"{"hidden":[64,64],"tau":0.1234567890123456789,"inner":{"lr":0.0003}}"#;
        let now = Config {
            tau: 0.123_456_789_012_345_68,
            ..Config::default()
        };
        assert!(record(&now).matches(old));
        assert!(record(&now).matches(record(&now).text()));
        let changed = [
            Config {
                smoothness: 0.1,
                ..now.clone()
            },
            Config {
                inner: Inner {
                    added: true,
                    ..now.inner.clone()
                },
                ..now.clone()
            },
            Config {
                tau: f64::from_bits(now.tau.to_bits() + 1),
                ..now.clone()
            },
        ];
        for c in &changed {
            assert!(!record(c).matches(old), "{c:?}");
        }
        // The last differs from `now` in the last bit of τ alone: no float is rounded away.
    }

    /// A recorded field this configuration does not have, a text that is not this
    /// configuration, and a field of another type never match.
    #[test]
    fn a_record_with_unknown_or_foreign_fields_does_not_match() {
        let now = record(&Config::default());
        for saved in [
            r#"{"hidden":[64,64],"tau":0.005,"removed":1}"#,
            r#"{"hidden":[64,64],"inner":{"lr":0.0003,"gone":true}}"#,
            r#"{"hidden":[64,64],"inner":3}"#,
            r#"{"hidden":"64x64"}"#,
            "[1, 2]",
            "not json",
            "",
        ] {
            assert!(!now.matches(saved), "{saved}");
        }
    }

    /// Through `state.json`: an earlier record loads, a different one is refused with both texts.
    #[test]
    fn state_files_of_earlier_records_load() {
        let dir = tempfile::tempdir().unwrap();
        let mut state = StateFile::new(dir.path(), "algo", &record(&Config::default()));
        state
            .fields
            .insert("config_json".into(), Value::from(r#"{"tau":0.005}"#));
        state.fields.insert("updates".into(), Value::from(7u64));
        state.write().unwrap();
        let read = StateFile::read(dir.path(), "algo", &record(&Config::default())).unwrap();
        assert_eq!(read.count("updates").unwrap(), 7);
        let other = Config {
            tau: 0.01,
            ..Config::default()
        };
        let err = StateFile::read(dir.path(), "algo", &record(&other))
            .err()
            .unwrap()
            .to_string();
        assert!(
            err.contains(r#"{"tau":0.005}"#) && err.contains("0.01"),
            "{err}"
        );
    }
}
