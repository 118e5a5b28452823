//! The checkpoint state file (`state.json`: algorithm, configuration text, counters) and exact
//! f64 values in JSON.

use std::fs;
use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::error::{invalid, LearnerError, Result};

/// `state.json` of a checkpoint: the algorithm's name, its configuration (as serialized text,
/// compared verbatim on load: a checkpoint continues exactly the run that wrote it, and no float
/// is re-parsed) and the algorithm's counters and scalars.
pub struct StateFile {
    path: PathBuf,
    pub fields: serde_json::Map<String, Value>,
}

impl StateFile {
    /// A new state for `algorithm` with `config_json`, to add fields to and [`StateFile::write`].
    pub fn new(dir: &Path, algorithm: &str, config_json: &str) -> StateFile {
        let mut fields = serde_json::Map::new();
        fields.insert("algorithm".into(), Value::from(algorithm));
        fields.insert("config_json".into(), Value::from(config_json));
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

    /// Reads `dir/state.json`, checking that it is `algorithm`'s with `config_json`.
    pub fn read(dir: &Path, algorithm: &str, config_json: &str) -> Result<StateFile> {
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
        if saved != config_json {
            return Err(file.bad(format!(
                "checkpoint configuration {saved} differs from this agent's {config_json}"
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
    config_json: &str,
    counters: &[(&str, u64)],
) -> Result<()> {
    let mut state = StateFile::new(dir, algorithm, config_json);
    for (k, v) in counters {
        state.fields.insert((*k).into(), Value::from(*v));
    }
    state.write()
}

/// Reads what [`write_state`] wrote, checking the name and configuration; returns the counters.
pub fn read_state(
    dir: &Path,
    algorithm: &str,
    config_json: &str,
    counters: &[&str],
) -> Result<Vec<u64>> {
    let state = StateFile::read(dir, algorithm, config_json)?;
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
