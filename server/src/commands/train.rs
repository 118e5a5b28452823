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
//!
//! `--sweep FILE --index I` trains run I of a sweep file; with `--learner URL --sweep-id ID` it
//! is a worker of that external sweep and reports the run to the learner service as it trains
//! ([`crate::sweep_worker`]).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use clap::Args;
use gyro_learner::algos::registry;
use gyro_learner::run::{self, RunDir, RunHooks, RunSpec, SweepSpec};
use gyro_learner::tensorboard::TensorBoardSink;
use gyro_learner::train::{JsonlSink, MetricSink, TeeSink};
use gyro_learner::LearnerError;
use gyro_sim::EvalReport;
use indicatif::{ProgressBar, ProgressStyle};

use crate::sweep_worker::{interrupted, stop_on_signals, OptionalSink, Reporter, WorkerEnd};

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
    /// Default: runs/train; with --sweep runs/NAME/INDEX, or runs/NAME/SWEEP_ID/INDEX with
    /// --sweep-id (so two sweeps of one file never share run directories).
    #[arg(long, env = "GYRO_OUT")]
    pub out: Option<PathBuf>,
    /// Train one run of a sweep file (gyro_learner::run::sweep): run --index of it, its spec
    /// exactly as the sweep expands it (no other spec flags).
    #[arg(long, value_name = "FILE", conflicts_with_all = [
        "spec", "algo", "dataset", "pretrain_steps", "offline_steps", "online_steps", "seed",
        "settings", "randomization", "env",
    ])]
    pub sweep: Option<PathBuf>,
    /// With --sweep: which run (from 0). Kubernetes Indexed Jobs set JOB_COMPLETION_INDEX.
    #[arg(long, env = "JOB_COMPLETION_INDEX")]
    pub index: Option<u32>,
    /// With --sweep: report the run to this learner service (gRPC URL) as run --index of its
    /// external sweep --sweep-id, which must have been started from the same file.
    #[arg(long, value_name = "URL", env = "GYRO_LEARNER_URL")]
    pub learner: Option<String>,
    /// With --learner: the sweep's id on the learner (`sweep-N`, printed by `gyroctl sweeps
    /// start`).
    #[arg(long, value_name = "ID", env = "GYRO_SWEEP_ID")]
    pub sweep_id: Option<String>,
    /// With --learner: the learner's bearer token.
    #[arg(long, env = "GYRO_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// With --learner: this worker's name on the run (default: the host name).
    #[arg(long, env = "GYRO_WORKER")]
    pub worker: Option<String>,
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
    /// process: repeat for several servers, or give a comma-separated list; instances are
    /// sharded across them, with failover.
    #[arg(
        long = "sim",
        value_name = "URL",
        env = "GYRO_SIMS",
        value_delimiter = ','
    )]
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

/// A progress bar of one run's updates.
pub fn progress_bar(prefix: &str) -> ProgressBar {
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} updates ({eta}) {msg}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_prefix(prefix.to_string());
    bar
}

/// Where a run's online phase steps: in process (no URLs) or on these simulator servers.
pub struct SimServers {
    urls: Vec<String>,
    options: crate::remote_env::RemoteEnvOptions,
}

impl SimServers {
    pub fn new(urls: &[String], max_wait_s: f64) -> anyhow::Result<SimServers> {
        Ok(SimServers {
            urls: urls.to_vec(),
            options: crate::remote_env::RemoteEnvOptions {
                max_wait: std::time::Duration::try_from_secs_f64(max_wait_s)
                    .context("--sim-max-wait must be a non-negative number of seconds")?,
                ..Default::default()
            },
        })
    }
}

/// Trains `plan` into `run_dir` (resuming from its latest checkpoint): events go to its
/// `metrics.jsonl`, a new TensorBoard file and `extra`; progress shows on `bar`.
pub fn train_into(
    plan: &run::Plan,
    run_dir: &RunDir,
    sims: &SimServers,
    extra: &mut dyn MetricSink,
    bar: &ProgressBar,
) -> gyro_learner::Result<EvalReport> {
    let mut jsonl = JsonlSink::create(&run_dir.metrics_path())?;
    let mut tensorboard = TensorBoardSink::create(&run_dir.dir, run_dir.resume_step)?;
    bar.set_length(plan.total_steps());
    let progress_bar = bar.clone();
    let mut progress = move |done: u64, _total: u64| {
        progress_bar.set_position(done);
        !interrupted()
    };
    let env = |config: &gyro_sim::EnvConfig, n: usize, seed: u64| {
        if sims.urls.is_empty() {
            return run::local_env(config, n, seed);
        }
        let remote = crate::remote_env::RemoteEnv::connect_with(
            &sims.urls,
            config.clone(),
            n,
            seed,
            sims.options.clone(),
        )
        .map_err(|e| LearnerError::Invalid(format!("{e:#}")))?;
        Ok(Box::new(remote) as Box<dyn gyro_learner::env::EnvSource>)
    };
    run::execute(
        plan,
        run_dir,
        RunHooks {
            sink: &mut TeeSink(TeeSink(&mut jsonl, &mut tensorboard), extra),
            progress: &mut progress,
            actors: None,
            env: &env,
            title_prefix: String::new(),
        },
    )
}

/// Dataset names that are not presets are files here.
pub fn dataset_path(name: &str) -> Result<PathBuf, String> {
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

/// Run `--index` of the sweep file `path`, and its default run directory.
pub fn sweep_run(path: &Path, index: Option<u32>) -> anyhow::Result<(RunSpec, PathBuf)> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read the sweep file {}", path.display()))?;
    let sweep = SweepSpec::parse(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let runs = sweep
        .expand()
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let index = index.context("--sweep needs --index I (or JOB_COMPLETION_INDEX)")?;
    let run = runs.get(index as usize).with_context(|| {
        format!(
            "--index {index} is outside the sweep `{}` ({} runs, indices 0–{})",
            sweep.name,
            runs.len(),
            runs.len() - 1
        )
    })?;
    let dir = PathBuf::from("runs")
        .join(&sweep.name)
        .join(index.to_string());
    Ok((run.spec.clone(), dir))
}

fn host_name() -> String {
    std::env::var("HOSTNAME")
        .ok()
        .or_else(|| std::fs::read_to_string("/etc/hostname").ok())
        .map(|h| h.trim().to_string())
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "worker".into())
}

pub fn run(args: TrainArgs) -> anyhow::Result<()> {
    let (spec, default_out) = match &args.sweep {
        Some(path) => sweep_run(path, args.index)?,
        None => {
            if args.learner.is_some() || args.sweep_id.is_some() {
                bail!("--learner and --sweep-id report one run of a sweep: give --sweep FILE");
            }
            (spec_of(&args)?, PathBuf::from("runs/train"))
        }
    };
    let out = match (&args.out, &args.sweep_id) {
        (Some(out), _) => out.clone(),
        (None, Some(id)) => match default_out.parent() {
            Some(sweep_dir) => sweep_dir
                .join(id)
                .join(default_out.file_name().unwrap_or_default()),
            None => default_out,
        },
        (None, None) => default_out,
    };
    let plan = run::plan(&spec, &dataset_path).map_err(anyhow::Error::msg)?;
    let existed = out.exists();
    let run_dir = RunDir::open(&out).with_context(|| format!("cannot create {}", out.display()))?;
    run_dir.keep_metrics_through_resume()?;
    let claimed = match (&args.learner, &args.sweep_id) {
        (Some(url), Some(sweep_id)) => Reporter::claim(
            url,
            args.token.as_deref(),
            sweep_id,
            args.index.unwrap_or(0),
            &plan.spec,
            &args.worker.clone().unwrap_or_else(host_name),
            run_dir.resume_step,
        )
        .map(Some),
        (None, None) => Ok(None),
        _ => bail!("--learner and --sweep-id go together"),
    };
    let mut reporter = match claimed {
        Ok(r) => r,
        Err(e) => {
            if !existed {
                // Leave nothing behind for a worker that never ran.
                let _ = std::fs::remove_dir_all(&out);
            }
            if let Some(done @ WorkerEnd::AlreadyFinished(_)) = e.downcast_ref::<WorkerEnd>() {
                eprintln!("{done}: nothing to do");
                return Ok(());
            }
            return Err(e);
        }
    };
    if reporter.is_some() {
        stop_on_signals();
    }
    if let Some(r) = &reporter {
        eprintln!(
            "reporting as {} of {} to {}",
            r.run_id,
            args.sweep_id.as_deref().unwrap_or_default(),
            args.learner.as_deref().unwrap_or_default()
        );
    }
    let bar = progress_bar(plan.algo.name);
    let sims = SimServers::new(&args.sim, args.sim_max_wait)?;
    let result = train_into(
        &plan,
        &run_dir,
        &sims,
        &mut OptionalSink(reporter.as_mut()),
        &bar,
    );
    bar.finish_and_clear();
    let report = match (result, reporter.as_mut()) {
        (Ok(report), Some(r)) => {
            r.finish(Ok(&report))?;
            report
        }
        (Ok(report), None) => report,
        (Err(LearnerError::Cancelled), Some(r)) if interrupted() => {
            bail!(
                "{} interrupted by a signal: started again, it resumes from its latest checkpoint",
                r.run_id
            )
        }
        (Err(LearnerError::Cancelled), Some(r)) => {
            return Err(
                WorkerEnd::Refused(format!("{} was stopped on the learner", r.run_id)).into(),
            )
        }
        (Err(e), Some(r)) => {
            let message = e.to_string();
            if let Err(report_error) = r.finish(Err(message.clone())) {
                eprintln!("{report_error:#}");
            }
            return Err(e.into());
        }
        (Err(e), None) => return Err(e.into()),
    };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print!(
            "{}",
            std::fs::read_to_string(out.join("report.md")).unwrap_or_default()
        );
        println!("run directory: {}", out.display());
    }
    Ok(())
}
