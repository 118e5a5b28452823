//! Configuration from `key=value` settings, one convention for every algorithm: `set` stores a
//! value (parsing it, naming the key on error), validation happens once, when the algorithm is
//! built. Flat serde configurations get their keys by reflection ([`set_config_field`]); the
//! small parsers serve the hand-written `set`s that also know aliases and presets.

use serde::de::DeserializeOwned;
use serde::Serialize;
use serde_json::Value;

use crate::error::{ensure, invalid, Result};

pub fn parse_f64(key: &str, v: &str) -> Result<f64> {
    v.trim()
        .parse::<f64>()
        .map_err(|_| invalid(format!("{key}: `{v}` is not a number")))
}

pub fn parse_usize(key: &str, v: &str) -> Result<usize> {
    v.trim()
        .parse::<usize>()
        .map_err(|_| invalid(format!("{key}: `{v}` is not a count")))
}

pub fn parse_bool(key: &str, v: &str) -> Result<bool> {
    match v.trim() {
        "true" | "1" | "yes" | "on" => Ok(true),
        "false" | "0" | "no" | "off" => Ok(false),
        _ => Err(invalid(format!("{key}: `{v}` is not true/false"))),
    }
}

/// `256x3` → [256, 256, 256]; `400,300` → [400, 300].
pub fn parse_hidden(value: &str) -> Result<Vec<usize>> {
    let bad = || {
        invalid(format!(
            "hidden: `{value}` is not WIDTHxDEPTH or a comma list of widths"
        ))
    };
    let widths: Vec<usize> = if let Some((w, d)) = value.split_once('x') {
        let w: usize = w.trim().parse().map_err(|_| bad())?;
        let d: usize = d.trim().parse().map_err(|_| bad())?;
        vec![w; d]
    } else {
        value
            .split(',')
            .map(|w| w.trim().parse().map_err(|_| bad()))
            .collect::<Result<_>>()?
    };
    ensure!(
        !widths.is_empty() && widths.iter().all(|&w| (1..=8192).contains(&w)) && widths.len() <= 16,
        "hidden: widths must be 1..=8192, at most 16 layers, got {value}"
    );
    Ok(widths)
}
/// Parses `raw` as a value of the same JSON kind as `current`.
fn parse_like(current: &Value, raw: &str) -> std::result::Result<Value, String> {
    let number = |s: &str| -> std::result::Result<Value, String> {
        let s = s.trim();
        if let Ok(u) = s.parse::<u64>() {
            return Ok(Value::from(u));
        }
        if let Ok(i) = s.parse::<i64>() {
            return Ok(Value::from(i));
        }
        let f: f64 = s.parse().map_err(|_| format!("`{s}` is not a number"))?;
        serde_json::Number::from_f64(f)
            .map(Value::Number)
            .ok_or_else(|| format!("`{s}` is not a finite number"))
    };
    match current {
        Value::Number(_) => number(raw),
        Value::Bool(_) => raw
            .trim()
            .parse::<bool>()
            .map(Value::Bool)
            .map_err(|_| format!("`{raw}` is not true or false")),
        Value::String(_) => Ok(Value::String(raw.trim().trim_matches('"').to_string())),
        Value::Array(_) => {
            if let Some((w, n)) = raw.trim().split_once('x') {
                let w = number(w)?;
                let n: usize = n
                    .trim()
                    .parse()
                    .map_err(|_| format!("`{raw}` is not WIDTHxDEPTH"))?;
                return Ok(Value::Array(vec![w; n]));
            }
            let inner = raw.trim().trim_start_matches('[').trim_end_matches(']');
            if inner.trim().is_empty() {
                return Ok(Value::Array(vec![]));
            }
            inner
                .split(',')
                .map(number)
                .collect::<std::result::Result<Vec<_>, _>>()
                .map(Value::Array)
        }
        _ => serde_json::from_str(raw).map_err(|e| format!("`{raw}`: {e}")),
    }
}

/// Splits `key=value`.
pub fn split_assignment(assignment: &str) -> Result<(&str, &str)> {
    assignment
        .split_once('=')
        .map(|(k, v)| (k.trim(), v.trim()))
        .ok_or_else(|| invalid(format!("`{assignment}` is not a key=value assignment")))
}

/// Sets one field of a flat serde configuration from its key and a string value. Numbers,
/// booleans, enum names (`mean-std`) and lists (`256x3`, `256,256` or `[256,256]`) are accepted;
/// an unknown key or an unparsable value is an error naming the key, the value and the valid keys.
pub fn set_config_field<T: Serialize + DeserializeOwned>(
    config: &mut T,
    key: &str,
    raw: &str,
) -> Result<()> {
    let key = key.trim();
    let mut value = serde_json::to_value(&*config)
        .map_err(|e| invalid(format!("serializing the configuration: {e}")))?;
    let map = value
        .as_object_mut()
        .ok_or_else(|| invalid("the configuration is not a key-value map"))?;
    let current = map.get(key).ok_or_else(|| {
        let mut keys: Vec<&str> = map.keys().map(String::as_str).collect();
        keys.sort_unstable();
        invalid(format!(
            "unknown configuration key `{key}`; valid keys: {}",
            keys.join(", ")
        ))
    })?;
    let new = parse_like(current, raw).map_err(|e| invalid(format!("`{key}={raw}`: {e}")))?;
    map.insert(key.to_string(), new);
    *config = serde_json::from_value(value).map_err(|e| invalid(format!("`{key}={raw}`: {e}")))?;
    Ok(())
}

/// Applies several `key=value` assignments in order.
pub fn apply_assignments<T, I, S>(config: &mut T, assignments: I) -> Result<()>
where
    T: Serialize + DeserializeOwned,
    I: IntoIterator<Item = S>,
    S: AsRef<str>,
{
    for a in assignments {
        let (k, v) = split_assignment(a.as_ref())?;
        set_config_field(config, k, v)?;
    }
    Ok(())
}

/// Deserializes a configuration from JSON, rejecting keys the configuration does not have
/// (flattened serde structs cannot use `deny_unknown_fields`).
pub fn config_from_json<T: Serialize + DeserializeOwned + Default>(json: &str) -> Result<T> {
    let given: Value =
        serde_json::from_str(json).map_err(|e| invalid(format!("configuration JSON: {e}")))?;
    let known = serde_json::to_value(T::default())
        .map_err(|e| invalid(format!("serializing the default configuration: {e}")))?;
    if let (Some(g), Some(k)) = (given.as_object(), known.as_object()) {
        if let Some(bad) = g.keys().find(|key| !k.contains_key(*key)) {
            return Err(invalid(format!("unknown configuration key `{bad}`")));
        }
    }
    serde_json::from_value(given).map_err(|e| invalid(format!("configuration JSON: {e}")))
}

/// `name` lies in [0, 1] (a discount, a Polyak rate).
pub fn check_unit(name: &str, value: f64) -> Result<()> {
    ensure!(
        (0.0..=1.0).contains(&value),
        "{name} must lie in [0, 1], got {value}"
    );
    Ok(())
}

/// What every actor-critic configuration checks: the sizes, one hidden layer at least in the
/// actor and the critics, γ and τ in [0, 1], and learning rates that are finite and positive.
pub fn check_actor_critic(
    (obs_dim, act_dim): (usize, usize),
    (actor_hidden, critic_hidden): (&[usize], &[usize]),
    (discount, tau): (f64, f64),
    learning_rates: &[(&str, f64)],
) -> Result<()> {
    ensure!(
        obs_dim >= 1 && act_dim >= 1,
        "obs_dim and act_dim must be ≥ 1, got {obs_dim} and {act_dim}"
    );
    ensure!(
        !actor_hidden.is_empty() && !critic_hidden.is_empty(),
        "the actor and the critics need at least one hidden layer"
    );
    check_unit("discount", discount)?;
    check_unit("tau", tau)?;
    for (name, lr) in learning_rates {
        ensure!(lr.is_finite() && *lr > 0.0, "{name} must be > 0, got {lr}");
    }
    Ok(())
}
