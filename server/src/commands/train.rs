//! `train`: one training run on this machine, written to a run directory.
//!
//! The command line is a run spec (`gyro_learner::run::RunSpec`, the same JSON `POST /api/runs`
//! takes: `--spec FILE`, or the flags below, which override the file's fields), trained by the one
//! orchestration the learner service uses too ([`gyro_learner::run`]): the same spec with the same
//! seed gives the same run here and on the server. The run directory holds what
//! [`gyro_learner::run::execute`] writes (run.json, metrics.jsonl, checkpoints/step-N/,
//! report.json, report.md, learning_curve.svg, step_response.svg) and a TensorBoard event file
//! `DIR/events.out.tfevents.<time>.<host>` (one new file per invocation; a resumed run's file
//! starts with a SessionLog START at the checkpoint's step, so TensorBoard drops what the earlier
//! files measured after it). An existing run there is resumed from its latest checkpoint.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use clap::Args;
use gyro_learner::algos::registry;
use gyro_learner::run::{self, RunDir, RunHooks, RunSpec};
use gyro_learner::tensorboard::TensorBoardSink;
use gyro_learner::train::{JsonlSink, TeeSink};
use indicatif::{ProgressBar, ProgressStyle};

#[derive(Args, Debug)]
#[command(after_help = algorithms_help())]
pub struct TrainArgs {
    /// A run spec (JSON, as `POST /api/runs` takes it); the flags below override its fields.
    #[arg(long, value_name = "FILE")]
    pub spec: Option<PathBuf>,
    /// Algorithm (see the list below).
    #[arg(long)]
    pub algo: Option<String>,
    /// Offline data: a preset name (fl-expert, fl-noisy, random, mixed; generated on the fly with
    /// 1000 episodes, or `--set dataset_episodes=N`) or a dataset file written by `gyro-server
    /// dataset`.
    #[arg(long)]
    pub dataset: Option<String>,
    /// Behaviour-cloning pretraining updates before the offline phase (QAM and TRQAM: v_ψ is
    /// pretrained, then v_θ and v₀ start from it; other algorithms ignore it). The same as
    /// `--set pretrain_steps=N`.
    #[arg(long)]
    pub pretrain_steps: Option<u64>,
    /// Updates on the dataset before any online step (default: 10 000 with a dataset, 0 without).
    #[arg(long)]
    pub offline_steps: Option<u64>,
    /// Batched environment steps online after the offline phase (default 0).
    #[arg(long)]
    pub online_steps: Option<u64>,
    /// Seed of everything random in the run (default 0).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Run directory (created; an existing run there is resumed from its latest checkpoint).
    #[arg(long, default_value = "runs/train")]
    pub out: PathBuf,
    /// Settings as key=value: loop keys (batch_size, num_envs, warmup_steps, updates_per_step,
    /// replay_capacity, eval_every, eval_trials, final_eval_trials, checkpoint_every, log_every,
    /// pretrain_steps), `dataset_episodes`, `observation` (errors, the default: the tracking
    /// errors' cosines and sines in place of the angles and references; raw: the simulator's
    /// observation) and the algorithm's keys (`gyro-server algorithms ALGO` lists them).
    #[arg(long = "set", value_name = "KEY=VALUE", num_args = 1..)]
    pub settings: Vec<String>,
    /// Domain randomization of the online environment and of every evaluation: none, report or
    /// original-code (default: the dataset's, or none without a dataset). The same as
    /// `--env '{"randomization": "PRESET"}'`.
    #[arg(long, value_name = "PRESET")]
    pub randomization: Option<String>,
    /// Environment fields (JSON object of gyro_sim's EnvConfig: friction, disk_variation,
    /// inertia_scale, substeps, reward, …) over the dataset's environment or the nominal model.
    #[arg(long, value_name = "JSON")]
    pub env: Option<String>,
    /// Run the online phase on remote simulator servers (`gyro-server sim`) instead of in
    /// process: repeat for several servers; instances are sharded across them, with failover.
    #[arg(long = "sim", value_name = "URL")]
    pub sim: Vec<String>,
    /// With --sim: seconds a step waits for a healthy server before the run fails.
    #[arg(long, default_value_t = 30.0)]
    pub sim_max_wait: f64,
    /// Print the final report as JSON (the `eval --json` schema) instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// The algorithms of this build, for `--help`.
fn algorithms_help() -> String {
    let mut text = String::from("Algorithms:\n");
    for e in registry::REGISTRY {
        text.push_str(&format!("  {:<7} {}\n", e.name, e.summary));
    }
    text
}

/// The run spec the command line describes.
pub fn spec_of(args: &TrainArgs) -> anyhow::Result<RunSpec> {
    let mut spec = match &args.spec {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read the run spec {}", path.display()))?;
            serde_json::from_str(&text)
                .with_context(|| format!("{} is not a run spec", path.display()))?
        }
        None => RunSpec::default(),
    };
    if let Some(algo) = &args.algo {
        spec.algo = algo.clone();
    }
    if spec.algo.trim().is_empty() {
        bail!(
            "--algo is required (or --spec FILE); one of: {}",
            registry::names()
        );
    }
    if args.dataset.is_some() {
        spec.dataset = args.dataset.clone();
    }
    spec.offline_steps = args.offline_steps.or(spec.offline_steps);
    spec.online_steps = args.online_steps.or(spec.online_steps);
    spec.seed = args.seed.or(spec.seed);
    if let Some(n) = args.pretrain_steps {
        spec.settings.insert("pretrain_steps".into(), n.to_string());
    }
    for s in &args.settings {
        let (k, v) = s
            .split_once('=')
            .with_context(|| format!("setting `{s}` is not KEY=VALUE"))?;
        spec.settings
            .insert(k.trim().to_string(), v.trim().to_string());
    }
    if spec.settings.contains_key(run::spec::ACTORS) && spec.settings[run::spec::ACTORS] != "local"
    {
        bail!(
            "actors={}: remote actors reach runs of the learner service (`gyro-server learner` or \
             `up`); `train` steps its own environments",
            spec.settings[run::spec::ACTORS]
        );
    }
    let mut env = spec.env.take().unwrap_or_default();
    if let Some(json) = &args.env {
        let fields: serde_json::Map<String, serde_json::Value> =
            serde_json::from_str(json).context("--env must be a JSON object")?;
        env.extend(fields);
    }
    if let Some(preset) = &args.randomization {
        env.insert("randomization".into(), preset.clone().into());
    }
    spec.env = (!env.is_empty()).then_some(env);
    Ok(spec)
}

/// Dataset names that are not presets are files here.
fn dataset_path(name: &str) -> Result<PathBuf, String> {
    let path = Path::new(name);
    if path.is_file() {
        Ok(path.to_path_buf())
    } else {
        Err(format!(
            "dataset `{name}` is neither a preset ({}) nor an existing file",
            gyro_learner::datagen::PRESETS.join(", ")
        ))
    }
}

pub fn run(args: TrainArgs) -> anyhow::Result<()> {
    let spec = spec_of(&args)?;
    let plan = run::plan(&spec, &dataset_path).map_err(anyhow::Error::msg)?;
    let run_dir =
        RunDir::open(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    run_dir.keep_metrics_through_resume()?;
    let mut jsonl = JsonlSink::create(&run_dir.metrics_path())?;
    let mut tensorboard = TensorBoardSink::create(&args.out, run_dir.resume_step)?;
    let bar = ProgressBar::new(plan.total_steps());
    bar.set_style(
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} updates ({eta}) {msg}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_prefix(plan.algo.name);
    let progress_bar = bar.clone();
    let mut progress = move |done: u64, _total: u64| {
        progress_bar.set_position(done);
        true
    };
    let remote = crate::remote_env::RemoteEnvOptions {
        max_wait: std::time::Duration::try_from_secs_f64(args.sim_max_wait)
            .context("--sim-max-wait must be a non-negative number of seconds")?,
        ..Default::default()
    };
    let env = |config: &gyro_sim::EnvConfig, n: usize, seed: u64| {
        if args.sim.is_empty() {
            return run::local_env(config, n, seed);
        }
        let remote = crate::remote_env::RemoteEnv::connect_with(
            &args.sim,
            config.clone(),
            n,
            seed,
            remote.clone(),
        )
        .map_err(|e| gyro_learner::LearnerError::Invalid(format!("{e:#}")))?;
        Ok(Box::new(remote) as Box<dyn gyro_learner::env::EnvSource>)
    };
    let report = run::execute(
        &plan,
        &run_dir,
        RunHooks {
            sink: &mut TeeSink(&mut jsonl, &mut tensorboard),
            progress: &mut progress,
            actors: None,
            env: &env,
            title_prefix: String::new(),
        },
    )?;
    bar.finish_and_clear();
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print!(
            "{}",
            std::fs::read_to_string(args.out.join("report.md")).unwrap_or_default()
        );
        println!("run directory: {}", args.out.display());
    }
    Ok(())
}
