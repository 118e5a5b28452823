//! `algorithms`: what the algorithm registry of this build holds — every algorithm with its one
//! line, or one algorithm's settings with their defaults (`--json`: the same as
//! `GET /api/algorithms`).

use clap::Args;
use gyro_learner::algos::registry::{self, Entry};
use serde_json::{json, Value};

#[derive(Args, Debug)]
pub struct AlgorithmsArgs {
    /// Show this algorithm's settings and their defaults.
    pub name: Option<String>,
    /// Print JSON: `[{"name", "summary", "defaults"}]`, or one object with NAME.
    #[arg(long)]
    pub json: bool,
}

/// One entry as the CLI and the HTTP API show it.
pub fn describe(entry: &Entry) -> Value {
    json!({ "name": entry.name, "summary": entry.summary, "defaults": entry.defaults() })
}

/// `key = value` lines of a configuration, nested objects as `outer.inner` (the keys `--set`
/// takes are the innermost names).
fn lines(prefix: &str, value: &Value, out: &mut Vec<String>) {
    match value {
        Value::Object(fields) => {
            for (k, v) in fields {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                lines(&key, v, out);
            }
        }
        other => out.push(format!("  {prefix} = {other}")),
    }
}

pub fn run(args: AlgorithmsArgs) -> anyhow::Result<()> {
    match &args.name {
        None if args.json => {
            let all: Vec<Value> = registry::REGISTRY.iter().map(describe).collect();
            println!("{}", serde_json::to_string_pretty(&all)?);
        }
        None => {
            for e in registry::REGISTRY {
                println!("{:<7} {}", e.name, e.summary);
            }
            println!("\n`gyro-server algorithms NAME` lists an algorithm's settings and defaults.");
        }
        Some(name) => {
            let entry = registry::lookup(name)?;
            if args.json {
                println!("{}", serde_json::to_string_pretty(&describe(entry))?);
            } else {
                println!("{} — {}\nsettings (defaults):", entry.name, entry.summary);
                let mut out = vec![];
                lines("", &entry.defaults(), &mut out);
                for l in out {
                    println!("{l}");
                }
            }
        }
    }
    Ok(())
}
