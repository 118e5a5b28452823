//! `export`: a trained run's deterministic policy as a file other runtimes run — ONNX
//! ([`gyro_learner::export`]: input `observation` [N, 9], the simulator's raw observation, output
//! `action` [N, 2]; flow policies and FQL also take `noise` [N, 2]). The file is checked against
//! the native policy on its embedded test vectors before it is written; what was written is
//! printed (or, with `--json`, one JSON object).

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, ValueEnum};
use gyro_learner::export::{onnx_for_run, ExportOptions, NoiseInput};
use gyro_learner::run::Which;

#[derive(Copy, Clone, Debug, PartialEq, Eq, ValueEnum)]
pub enum ExportFormat {
    Onnx,
}

/// How the noise input of flow policies and FQL is declared.
#[derive(Copy, Clone, Debug, PartialEq, Eq, ValueEnum)]
pub enum NoiseArg {
    /// An input with a zero default (an initializer of the same name): onnxruntime lets it be
    /// fed and uses 0, the deterministic policy, when it is not; runtimes that fold initializers
    /// (tract) always use 0.
    Optional,
    /// A required [N, 2] input (zeros for the deterministic policy).
    Required,
}

#[derive(Args, Debug)]
pub struct ExportArgs {
    /// The run directory (written by `gyro-server train` or the learner service).
    #[arg(long, value_name = "DIR")]
    pub checkpoint: PathBuf,
    /// Which checkpoint: best (the best evaluation's policy, else the latest) or latest.
    #[arg(long, default_value = "best")]
    pub which: Which,
    /// File format.
    #[arg(long, value_enum, default_value = "onnx")]
    pub format: ExportFormat,
    /// The file to write.
    #[arg(short = 'o', long = "output", value_name = "FILE")]
    pub output: PathBuf,
    /// The `noise` input of flow policies and FQL.
    #[arg(long, value_enum, default_value = "optional")]
    pub noise: NoiseArg,
    /// Observations (with native actions) embedded as test vectors.
    #[arg(long, default_value_t = 16)]
    pub test_vectors: usize,
    /// Print what was written as JSON: {"path","size","algorithm","updates","checkpoint",…}.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: ExportArgs) -> anyhow::Result<()> {
    let ExportFormat::Onnx = args.format;
    let options = ExportOptions {
        noise: match args.noise {
            NoiseArg::Optional => NoiseInput::Optional,
            NoiseArg::Required => NoiseInput::Required,
        },
        test_vectors: args.test_vectors,
    };
    let exported = onnx_for_run(&args.checkpoint, args.which, &options)
        .with_context(|| format!("exporting {}", args.checkpoint.display()))?;
    // Written beside the target and renamed over it: a reader never sees half a file.
    let tmp = args.output.with_extension("onnx.tmp");
    std::fs::write(&tmp, &exported.bytes)
        .with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, &args.output)
        .with_context(|| format!("cannot write {}", args.output.display()))?;
    if args.json {
        let mut value = serde_json::to_value(&exported)?;
        value["path"] = args.output.display().to_string().into();
        println!("{value}");
    } else {
        let noise = exported
            .noise_input
            .map_or("none".to_string(), |n| n.name().to_string());
        println!(
            "wrote {} ({} bytes, ONNX opset {})\n  algorithm  {} after {} updates (checkpoint {})\n  policy     {}\n  features   {} (encoded inside the graph)\n  noise      {noise}\n  check      {} embedded test vectors: the graph's operations in f32 vs the native policy, max |Δaction| {:.1e}",
            args.output.display(),
            exported.size,
            exported.opset,
            exported.algorithm,
            exported.updates,
            exported.checkpoint,
            exported.policy,
            exported.observation,
            exported.test_vectors,
            exported.max_test_deviation,
        );
    }
    Ok(())
}
