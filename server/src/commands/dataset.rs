//! `dataset`: generate a named offline dataset from the simulator and write it as safetensors.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use gyro_learner::datagen::{self, DataSource};
use gyro_sim::EnvConfig;
use indicatif::{ProgressBar, ProgressStyle};

use crate::util::envargs::EnvArgs;

#[derive(Args, Debug)]
pub struct DatasetArgs {
    /// Named preset: fl-expert (FL, no noise), fl-noisy (FL + N(0, 0.3²) action noise), random
    /// (uniform actions), mixed (half fl-noisy, half random instances).
    #[arg(long, default_value = "fl-noisy")]
    pub preset: String,
    /// Override the preset's behaviour policy: fl, random or mixed.
    #[arg(long, value_name = "fl|random|mixed")]
    pub source: Option<String>,
    /// Override the Gaussian action-noise standard deviation of FL (normalized units).
    #[arg(long, value_name = "σ")]
    pub noise: Option<f64>,
    /// Number of 110-step episodes.
    #[arg(long, default_value_t = 1000)]
    pub episodes: usize,
    /// Seed of the episodes' starts and of the noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output file (safetensors with JSON metadata; readable with the Python `safetensors` package).
    #[arg(short = 'o', long = "output", value_name = "FILE")]
    pub output: PathBuf,
    #[command(flatten)]
    pub env: EnvArgs,
}

pub fn run(args: DatasetArgs) -> anyhow::Result<()> {
    let mut spec = datagen::preset(&args.preset)?;
    let noise_of = |s: &DataSource| match s {
        DataSource::Fl { noise } | DataSource::Mixed { noise, .. } => *noise,
        DataSource::Random => 0.3,
    };
    if let Some(source) = &args.source {
        let noise = noise_of(&spec.source);
        spec.source = match source.as_str() {
            "fl" => DataSource::Fl { noise },
            "random" => DataSource::Random,
            "mixed" => DataSource::Mixed {
                noise,
                fl_fraction: 0.5,
            },
            other => anyhow::bail!("unknown --source `{other}` (known: fl, random, mixed)"),
        };
    }
    if let Some(noise) = args.noise {
        spec.source = match spec.source {
            DataSource::Fl { .. } => DataSource::Fl { noise },
            DataSource::Mixed { fl_fraction, .. } => DataSource::Mixed { noise, fl_fraction },
            DataSource::Random => anyhow::bail!("--noise has no meaning for random actions"),
        };
    }
    spec.episodes = args.episodes;
    spec.seed = args.seed;
    spec.env = args.env.apply(EnvConfig::default())?;
    spec.validate()?;
    let bar = ProgressBar::new(spec.episodes as u64);
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} episodes ({eta})")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_message(spec.name.clone());
    let dataset = datagen::generate(&spec, |done| {
        bar.set_position(done as u64);
        true
    })?;
    bar.finish_and_clear();
    dataset
        .save(&args.output)
        .with_context(|| format!("cannot write {}", args.output.display()))?;
    let rewards = &dataset.columns().rewards;
    println!(
        "wrote {} transitions ({} episodes, {}) to {} · mean reward {:.4}",
        dataset.len(),
        dataset.meta.episodes,
        dataset.meta.generating_policy,
        args.output.display(),
        rewards.iter().map(|&r| r as f64).sum::<f64>() / rewards.len().max(1) as f64
    );
    Ok(())
}
