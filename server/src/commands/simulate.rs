//! `simulate`: the in-process batched simulator driven by recorded actions, its every output
//! written as NumPy arrays — a trajectory to inspect, and the reference that clients of the
//! simulator service are held against bit for bit (`client/python/tests`: a `GyroVectorEnv` over
//! gRPC must see exactly these arrays).
//!
//! Input: `--actions FILE.npy`, float32 of shape [T, N, 2] (C order). The batch is
//! `BatchEnv(N, --seed, --env-config)`, as `CreateBatch(N, seed, env_config_json)` builds it;
//! it is reset, then stepped T times. Output in `-o DIR`: `observations.npy` float32
//! [T+1, N, 9], `rewards.npy` float32 [T+1, N], `terminated.npy`, `truncated.npy`, `first.npy`
//! uint8 [T+1, N]; row 0 is the reset, row t the t-th step — the arrays a gRPC client receives
//! from Reset and the T Steps, autoresets included (the server's next-step contract).

use std::fs::File;
use std::io::{BufReader, BufWriter};
use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context};
use clap::Args;
use gyro_sim::{BatchEnv, EnvConfig, ACT_DIM, OBS_DIM};
use npyz::WriterBuilder;

#[derive(Args, Debug)]
pub struct SimulateArgs {
    /// Seed of the batch (instance i's episodes depend only on (seed, i)).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Environment configuration as JSON (gyro_sim::EnvConfig, as the service's env_config_json:
    /// missing fields take their defaults, unknown ones are errors).
    #[arg(long, value_name = "JSON", default_value = "")]
    pub env_config: String,
    /// The actions: a float32 .npy file of shape [T, N, 2]; N is the batch size.
    #[arg(long, value_name = "FILE.npy")]
    pub actions: PathBuf,
    /// Where the arrays are written (created if missing).
    #[arg(short = 'o', long = "out", value_name = "DIR")]
    pub out: PathBuf,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Reads a float32 array of rank 3 with last dimension 2, C order: (T, N, values).
fn read_actions(path: &Path) -> anyhow::Result<(usize, usize, Vec<f32>)> {
    let file = File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let npy = npyz::NpyFile::new(BufReader::new(file))
        .with_context(|| format!("{} is not a .npy file", path.display()))?;
    let shape = npy.shape().to_vec();
    ensure!(
        npy.order() == npyz::Order::C,
        "{}: Fortran-ordered arrays are not read; save a C-ordered one (np.ascontiguousarray)",
        path.display()
    );
    let dtype = npy.dtype().descr();
    ensure!(
        dtype == "'<f4'",
        "{}: the actions must be float32 (<f4), the file holds {dtype}",
        path.display()
    );
    let &[steps, count, width] = shape.as_slice() else {
        bail!(
            "{}: the actions must have shape [T, N, {ACT_DIM}], the file's is {shape:?}",
            path.display()
        );
    };
    ensure!(
        width == ACT_DIM as u64 && count > 0,
        "{}: the actions must have shape [T, N ≥ 1, {ACT_DIM}], the file's is {shape:?}",
        path.display()
    );
    let values: Vec<f32> = npy
        .into_vec()
        .with_context(|| format!("cannot read the actions in {}", path.display()))?;
    Ok((steps as usize, count as usize, values))
}

fn write_npy<T: npyz::AutoSerialize + Copy>(
    dir: &Path,
    name: &str,
    shape: &[u64],
    values: &[T],
) -> anyhow::Result<()> {
    let path = dir.join(name);
    let write = || -> std::io::Result<()> {
        let mut writer = npyz::WriteOptions::new()
            .default_dtype()
            .shape(shape)
            .writer(BufWriter::new(File::create(&path)?))
            .begin_nd()?;
        writer.extend(values.iter().copied())?;
        writer.finish()
    };
    write().with_context(|| format!("cannot write {}", path.display()))
}

pub fn run(args: SimulateArgs) -> anyhow::Result<()> {
    let config = EnvConfig::from_json(&args.env_config).context("--env-config")?;
    let (steps, count, actions) = read_actions(&args.actions)?;
    let mut env = BatchEnv::new(config, count, args.seed, 1)?;
    let rows = steps + 1;
    let mut observations = Vec::with_capacity(rows * count * OBS_DIM);
    let mut rewards = Vec::with_capacity(rows * count);
    let (mut terminated, mut truncated, mut first) = (
        Vec::with_capacity(rows * count),
        Vec::with_capacity(rows * count),
        Vec::with_capacity(rows * count),
    );
    let mut keep = |b: &gyro_sim::StepBuffers| {
        observations.extend_from_slice(&b.observations);
        rewards.extend_from_slice(&b.rewards);
        terminated.extend_from_slice(&b.terminated);
        truncated.extend_from_slice(&b.truncated);
        first.extend_from_slice(&b.first);
    };
    keep(env.reset());
    for (t, a) in actions.chunks_exact(count * ACT_DIM).enumerate() {
        keep(
            env.step(a)
                .with_context(|| format!("step {t} of {}", args.actions.display()))?,
        );
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let (r, n) = (rows as u64, count as u64);
    write_npy(
        &args.out,
        "observations.npy",
        &[r, n, OBS_DIM as u64],
        &observations,
    )?;
    write_npy(&args.out, "rewards.npy", &[r, n], &rewards)?;
    write_npy(&args.out, "terminated.npy", &[r, n], &terminated)?;
    write_npy(&args.out, "truncated.npy", &[r, n], &truncated)?;
    write_npy(&args.out, "first.npy", &[r, n], &first)?;
    let episodes_ended: usize = truncated
        .iter()
        .chain(&terminated)
        .map(|&f| f as usize)
        .sum();
    if args.json {
        println!(
            "{}",
            serde_json::json!({
                "count": count, "steps": steps, "seed": args.seed,
                "episodes_ended": episodes_ended, "out": args.out,
            })
        );
    } else {
        println!(
            "{count} instances, seed {}, {steps} steps ({episodes_ended} episode ends): arrays in {}",
            args.seed,
            args.out.display()
        );
    }
    Ok(())
}
