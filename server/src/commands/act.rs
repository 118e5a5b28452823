//! `act`: a trained run's native policy on observations given as JSON on stdin — the reference
//! an exported file is checked against from outside Rust (`scripts/check_onnx.py` with
//! onnxruntime).
//!
//! Input: `{"observations": [[9 numbers], …], "noise": [[2 numbers], …]}` (rows of the
//! simulator's raw observation; `noise`, optional, is x₀ of a flow policy or z of FQL, one row per
//! observation). Output: `{"actions": [[2 numbers], …]}`, the deterministic policy's actions (the
//! evaluation protocol's), or those from the given noise.

use std::io::Read;
use std::path::PathBuf;

use anyhow::{bail, Context};
use clap::Args;
use gyro_learner::run::{checkpoints, Which};
use gyro_sim::{ACT_DIM, OBS_DIM};
use serde::Deserialize;

#[derive(Args, Debug)]
pub struct ActArgs {
    /// The run directory (written by `gyro-server train` or the learner service).
    #[arg(long, value_name = "DIR")]
    pub checkpoint: PathBuf,
    /// Which checkpoint: best (the best evaluation's policy, else the latest) or latest.
    #[arg(long, default_value = "best")]
    pub which: Which,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Request {
    observations: Vec<Vec<f32>>,
    #[serde(default)]
    noise: Option<Vec<Vec<f32>>>,
}

/// Rows of `width` numbers, flattened; `what` names them in errors.
fn flatten(rows: &[Vec<f32>], width: usize, what: &str) -> anyhow::Result<Vec<f32>> {
    if let Some((i, row)) = rows.iter().enumerate().find(|(_, r)| r.len() != width) {
        bail!("{what} row {i} has {} values, expected {width}", row.len());
    }
    Ok(rows.concat())
}

pub fn run(args: ActArgs) -> anyhow::Result<()> {
    let mut text = String::new();
    std::io::stdin()
        .read_to_string(&mut text)
        .context("reading stdin")?;
    let request: Request = serde_json::from_str(&text)
        .context(r#"stdin is not {"observations": [[9 numbers], …], "noise": [[2 numbers], …]}"#)?;
    let observations = flatten(&request.observations, OBS_DIM, "observation")?;
    let (mut algo, _, _) = checkpoints::load(&args.checkpoint, args.which)
        .with_context(|| format!("loading {}", args.checkpoint.display()))?;
    let n = request.observations.len();
    let mut actions = vec![0.0f32; n * ACT_DIM];
    match &request.noise {
        Some(noise) => {
            if noise.len() != n {
                bail!("{} noise rows for {n} observations", noise.len());
            }
            let noise = flatten(noise, ACT_DIM, "noise")?;
            algo.act_from_noise(&observations, &noise, &mut actions)?;
        }
        None => algo.act(
            &observations,
            &mut actions,
            &mut gyro_learner::rng::seeded(0),
            false,
        )?,
    }
    let rows: Vec<&[f32]> = actions.chunks_exact(ACT_DIM).collect();
    println!("{}", serde_json::json!({ "actions": rows }));
    Ok(())
}
