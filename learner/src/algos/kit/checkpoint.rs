//! The checkpoint state file (`state.json`: algorithm, configuration text, counters) and exact
//! f64 values in JSON.

use std::fs;
use std::path::Path;

use serde_json::Value;

use crate::error::{invalid, LearnerError, Result};

/// Writes `state.json`: the algorithm's name, its configuration (as serialized text, compared
/// verbatim on load) and its counters.
pub fn write_state(
    dir: &Path,
    algorithm: &str,
    config_json: &str,
    counters: &[(&str, u64)],
) -> Result<()> {
    let mut state = serde_json::Map::new();
    state.insert("algorithm".into(), Value::from(algorithm));
    state.insert("config_json".into(), Value::from(config_json));
    for (k, v) in counters {
        state.insert((*k).into(), Value::from(*v));
    }
    let path = dir.join("state.json");
    let text = serde_json::to_string_pretty(&Value::Object(state))
        .map_err(|e| invalid(format!("serializing the agent state: {e}")))?;
    fs::write(&path, text).map_err(|source| LearnerError::Io { path, source })
}

/// Reads what [`write_state`] wrote, checking the name and configuration; returns the counters.
pub fn read_state(
    dir: &Path,
    algorithm: &str,
    config_json: &str,
    counters: &[&str],
) -> Result<Vec<u64>> {
    let path = dir.join("state.json");
    let text = fs::read_to_string(&path).map_err(|source| LearnerError::Io {
        path: path.clone(),
        source,
    })?;
    let bad = |m: String| LearnerError::BadFile {
        path: path.clone(),
        message: m,
    };
    let state: Value = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
    let name = state.get("algorithm").and_then(Value::as_str).unwrap_or("");
    if name != algorithm {
        return Err(bad(format!("checkpoint of `{name}`, not `{algorithm}`")));
    }
    let saved = state
        .get("config_json")
        .and_then(Value::as_str)
        .unwrap_or("");
    if saved != config_json {
        return Err(bad(format!(
            "checkpoint configuration {saved} differs from this agent's {config_json}"
        )));
    }
    counters
        .iter()
        .map(|k| {
            state
                .get(*k)
                .and_then(Value::as_u64)
                .ok_or_else(|| bad(format!("`{k}` is missing or not a count")))
        })
        .collect()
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
