//! `train`: one training run on this machine, written to a run directory.
//!
//! `DIR/metrics.jsonl` (one event per line: key, value, step, time), the same events as a
//! TensorBoard event file `DIR/events.out.tfevents.<time>.<host>` (one new file per invocation;
//! a resumed run's file starts with a SessionLog START at the checkpoint's step, so TensorBoard
//! drops what the earlier files measured after it), `DIR/checkpoints/step-N/`,
//! `DIR/run.json` (the algorithm and every setting, so `eval --checkpoint DIR` can rebuild it),
//! `DIR/report.json` (the `eval --json` schema), `DIR/report.md` (the spec §9 table) and plots
//! (`learning_curve.svg`, `step_response.svg`).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use clap::Args;
use gyro_learner::algo::{AlgoPolicy, Algorithm};
use gyro_learner::algos::bc::{Bc, BcConfig};
use gyro_learner::algos::common::config_from_json;
use gyro_learner::algos::fql::{Fql, FqlConfig};
use gyro_learner::algos::{
    Parpi, ParpiConfig, Qam, QamConfig, Sac, SacConfig, Td3, Td3Config, Trqam, TrqamConfig,
};
use gyro_learner::datagen;
use gyro_learner::env::LocalEnv;
use gyro_learner::features::{Encoded, Observation};
use gyro_learner::rng::seeded;
use gyro_learner::tensorboard::TensorBoardSink;
use gyro_learner::train::{latest_checkpoint, JsonlSink, TeeSink, TrainConfig, Trainer};
use gyro_learner::Dataset;
use gyro_sim::Scenario;
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};

/// The setting every algorithm accepts: which observation features its networks see (`errors`,
/// the default, see `gyro_learner::features`; `raw`, the simulator's observation). `run.json`
/// records it beside the algorithm's configuration; a run.json without it is a raw run.
pub const OBSERVATION_KEY: &str = "observation";

/// Algorithms `train` can run in this version.
pub const ALGORITHMS: &str = "bc, qam, trqam, fql, sac, td3, parpi";

#[derive(Args, Debug)]
pub struct TrainArgs {
    /// Algorithm: bc, qam, trqam, fql (flow policies); sac, td3, parpi (Gaussian/deterministic).
    #[arg(long)]
    pub algo: String,
    /// Offline data: a preset name (fl-expert, fl-noisy, random, mixed; generated on the fly with
    /// 1000 episodes) or a dataset file written by `gyro-server dataset`.
    #[arg(long)]
    pub dataset: Option<String>,
    /// Behaviour-cloning pretraining updates before the offline phase (QAM and TRQAM: v_ψ is
    /// pretrained, then v_θ and v₀ start from it; other algorithms ignore it).
    #[arg(long, default_value_t = 0)]
    pub pretrain_steps: u64,
    /// Updates on the dataset before any online step.
    #[arg(long, default_value_t = 10_000)]
    pub offline_steps: u64,
    /// Batched environment steps online after the offline phase.
    #[arg(long, default_value_t = 0)]
    pub online_steps: u64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Run directory (created; an existing run there is resumed from its latest checkpoint).
    #[arg(long, default_value = "runs/train")]
    pub out: PathBuf,
    /// Settings as key=value: loop keys (batch_size, num_envs, warmup_steps, updates_per_step,
    /// replay_capacity, eval_every, eval_trials, final_eval_trials, checkpoint_every, log_every)
    /// `observation` (errors, the default: the tracking errors' cosines and sines in place of the
    /// angles and references; raw: the simulator's observation — any algorithm) and the algorithm's keys
    /// (bc: lr, grad_clip, hidden, flow_steps).
    #[arg(long = "set", value_name = "KEY=VALUE", num_args = 1..)]
    pub settings: Vec<String>,
    /// Run the online phase on remote simulator servers (`gyro-server sim`) instead of in
    /// process: repeat for several servers; instances are sharded across them, with failover.
    #[arg(long = "sim", value_name = "URL")]
    pub sim: Vec<String>,
    /// With --sim: seconds a step waits for a healthy server before the run fails.
    #[arg(long, default_value_t = 30.0)]
    pub sim_max_wait: f64,
    /// Domain randomization of the online environment and of every evaluation: none, report or
    /// original-code (default: the dataset's, or none without a dataset)
    #[arg(long, value_name = "PRESET")]
    pub randomization: Option<String>,
}

/// What `run.json` records.
#[derive(Serialize, Deserialize)]
pub struct RunFile {
    pub algo: String,
    pub algo_config: serde_json::Value,
    pub train: TrainConfig,
    pub dataset: Option<String>,
}

fn parse_settings(settings: &[String]) -> anyhow::Result<Vec<(String, String)>> {
    settings
        .iter()
        .map(|s| {
            s.split_once('=')
                .map(|(k, v)| (k.trim().to_string(), v.trim().to_string()))
                .with_context(|| format!("setting `{s}` is not KEY=VALUE"))
        })
        .collect()
}

fn set_loop(cfg: &mut TrainConfig, key: &str, value: &str) -> anyhow::Result<bool> {
    let n = || {
        value
            .parse::<u64>()
            .with_context(|| format!("{key}: `{value}` is not a count"))
    };
    match key {
        "batch_size" => cfg.batch_size = n()? as usize,
        "num_envs" => cfg.num_envs = n()? as usize,
        "warmup_steps" => cfg.warmup_steps = n()?,
        "updates_per_step" => cfg.updates_per_step = n()? as usize,
        "replay_capacity" => cfg.replay_capacity = n()? as usize,
        "eval_every" => cfg.eval_every = n()?,
        "eval_trials" => cfg.eval_trials = n()? as usize,
        "final_eval_trials" => cfg.final_eval_trials = n()? as usize,
        "checkpoint_every" => cfg.checkpoint_every = n()?,
        "log_every" => cfg.log_every = n()?,
        "actors" => bail!(
            "actors={value}: remote actors reach runs of the learner service (`gyro-server learner` \
             or `up`); `train` steps its own environments"
        ),
        _ => return Ok(false),
    }
    Ok(true)
}

/// Builds the algorithm named `name` with `settings` applied.
pub fn build_algorithm(
    name: &str,
    settings: &[(String, String)],
    seed: u64,
) -> anyhow::Result<(Box<dyn Algorithm>, serde_json::Value)> {
    let mut rng = seeded(seed ^ 0xA160_0000);
    // `observation` belongs to no algorithm's config: it wraps whichever is built.
    let mut observation = Observation::default();
    for (k, v) in settings {
        if k == OBSERVATION_KEY {
            observation = Observation::parse(v)?;
        }
    }
    let settings = settings.iter().filter(|(k, _)| k != OBSERVATION_KEY);
    macro_rules! build {
        ($config:ty, $algo:ty) => {{
            let mut cfg = <$config>::default();
            for (k, v) in settings {
                cfg.set(k, v)?;
            }
            let mut json = serde_json::to_value(&cfg)?;
            if let Some(fields) = json.as_object_mut() {
                fields.insert(OBSERVATION_KEY.into(), observation.name().into());
            }
            let algo: Box<dyn Algorithm> = Box::new(<$algo>::new(cfg, &mut rng)?);
            Ok((Encoded::wrap(algo, observation), json))
        }};
    }
    match name {
        "bc" => build!(BcConfig, Bc),
        "qam" => build!(QamConfig, Qam),
        "trqam" => build!(TrqamConfig, Trqam),
        "fql" => build!(FqlConfig, Fql),
        "sac" => build!(SacConfig, Sac),
        "td3" => build!(Td3Config, Td3),
        "parpi" => build!(ParpiConfig, Parpi),
        other => bail!("unknown or unavailable algorithm `{other}` (available: {ALGORITHMS})"),
    }
}

/// The algorithm `name` built from a configuration saved as JSON (run.json).
fn algorithm_from_json(
    name: &str,
    config: &serde_json::Value,
) -> anyhow::Result<Box<dyn Algorithm>> {
    let mut rng = seeded(0);
    let observation = recorded_observation(config)?;
    let mut config = config.clone();
    if let Some(fields) = config.as_object_mut() {
        fields.remove(OBSERVATION_KEY);
    }
    let json = config.to_string();
    let algo: Box<dyn Algorithm> = match name {
        "bc" => Box::new(Bc::new(serde_json::from_value(config)?, &mut rng)?),
        "qam" => Box::new(Qam::new(config_from_json(&json)?, &mut rng)?),
        "trqam" => Box::new(Trqam::new(config_from_json(&json)?, &mut rng)?),
        "fql" => Box::new(Fql::new(config_from_json(&json)?, &mut rng)?),
        "sac" => Box::new(Sac::new(config_from_json(&json)?, &mut rng)?),
        "td3" => Box::new(Td3::new(config_from_json(&json)?, &mut rng)?),
        "parpi" => Box::new(Parpi::new(config_from_json(&json)?, &mut rng)?),
        other => bail!("run.json names algorithm `{other}`, which this version cannot load (available: {ALGORITHMS})"),
    };
    Ok(Encoded::wrap(algo, observation))
}

/// The observation features a run's recorded algorithm configuration names.
pub fn recorded_observation(config: &serde_json::Value) -> anyhow::Result<Observation> {
    match config.get(OBSERVATION_KEY) {
        Some(serde_json::Value::String(name)) => Ok(Observation::parse(name)?),
        Some(other) => bail!("run.json: `{OBSERVATION_KEY}` is {other}, not a name"),
        // Runs recorded before the setting existed saw the simulator's observation.
        None => Ok(Observation::Raw),
    }
}

/// Rebuilds the algorithm a run directory describes and loads its latest checkpoint.
pub fn load_trained(dir: &Path) -> anyhow::Result<(Box<dyn Algorithm>, RunFile, PathBuf)> {
    let run_path = dir.join("run.json");
    let text = std::fs::read_to_string(&run_path)
        .with_context(|| format!("{} is not a run directory (no run.json)", dir.display()))?;
    let run: RunFile = serde_json::from_str(&text)
        .with_context(|| format!("cannot parse {}", run_path.display()))?;
    let mut algo = algorithm_from_json(&run.algo, &run.algo_config)?;
    let checkpoint = latest_checkpoint(&dir.join("checkpoints"))
        .with_context(|| format!("{} has no checkpoint", dir.display()))?;
    algo.load(&checkpoint)
        .with_context(|| format!("cannot load {}", checkpoint.display()))?;
    Ok((algo, run, checkpoint))
}

fn load_dataset(spec: &str, seed: u64) -> anyhow::Result<Dataset> {
    if datagen::PRESETS.contains(&spec) {
        let mut preset = datagen::preset(spec)?;
        preset.seed = seed;
        return Ok(datagen::generate(&preset, |_| true)?);
    }
    let path = Path::new(spec);
    if !path.exists() {
        bail!(
            "dataset `{spec}` is neither a preset ({}) nor an existing file",
            datagen::PRESETS.join(", ")
        );
    }
    Ok(Dataset::load(path)?)
}

pub fn run(args: TrainArgs) -> anyhow::Result<()> {
    let settings = parse_settings(&args.settings)?;
    let mut train = TrainConfig {
        pretrain_steps: args.pretrain_steps,
        offline_steps: args.offline_steps,
        online_steps: args.online_steps,
        seed: args.seed,
        ..TrainConfig::default()
    };
    let mut algo_settings = vec![];
    for (k, v) in &settings {
        if !set_loop(&mut train, k, v)? {
            algo_settings.push((k.clone(), v.clone()));
        }
    }
    // The report's TD3 configuration also fixes the loop's batch and warm-up, unless set.
    if args.algo == "td3"
        && algo_settings
            .iter()
            .any(|(k, v)| k == "preset" && v == "report")
    {
        let given = |key: &str| settings.iter().any(|(k, _)| k == key);
        if !given("batch_size") {
            train.batch_size = gyro_learner::algos::td3::Td3Config::report().recommended_batch();
        }
        if !given("warmup_steps") {
            train.warmup_steps =
                gyro_learner::algos::td3::Td3Config::report().recommended_warmup(train.num_envs);
        }
    }
    let (mut algo, algo_config) = build_algorithm(&args.algo, &algo_settings, args.seed)?;
    train.validate()?;
    let dataset = match &args.dataset {
        Some(d) => Some(load_dataset(d, args.seed)?),
        None if train.offline_steps > 0 => {
            bail!("--offline-steps needs --dataset (or pass --offline-steps 0)")
        }
        None => None,
    };
    if let Some(d) = &dataset {
        train.env = d.meta.env_config.clone();
    }
    if let Some(preset) = &args.randomization {
        train.env.randomization = preset
            .parse::<gyro_sim::config::Randomization>()
            .with_context(|| format!("--randomization {preset}"))?;
    }
    std::fs::create_dir_all(args.out.join("checkpoints"))
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let run_file = RunFile {
        algo: args.algo.clone(),
        algo_config,
        train: train.clone(),
        dataset: args.dataset.clone(),
    };
    std::fs::write(
        args.out.join("run.json"),
        serde_json::to_string_pretty(&run_file)?,
    )?;
    let resume = latest_checkpoint(&args.out.join("checkpoints"));
    let mut sink = JsonlSink::create(&args.out.join("metrics.jsonl"))?;
    let resumed_at = resume.as_deref().and_then(|c| {
        c.file_name()?
            .to_str()?
            .strip_prefix("step-")?
            .parse::<u64>()
            .ok()
    });
    let mut tensorboard = TensorBoardSink::create(&args.out, resumed_at)?;
    let bar =
        ProgressBar::new(train.offline_steps + train.online_steps * train.updates_per_step as u64);
    bar.set_style(
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} updates ({eta}) {msg}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_prefix(args.algo.clone());
    let mut env: Option<Box<dyn gyro_learner::env::EnvSource>> = if train.online_steps == 0 {
        None
    } else if args.sim.is_empty() {
        Some(Box::new(LocalEnv::new(
            train.env.clone(),
            train.num_envs,
            train.seed,
            1,
        )?))
    } else {
        let options = crate::remote_env::RemoteEnvOptions {
            max_wait: std::time::Duration::try_from_secs_f64(args.sim_max_wait)
                .context("--sim-max-wait must be a non-negative number of seconds")?,
            ..Default::default()
        };
        Some(Box::new(crate::remote_env::RemoteEnv::connect_with(
            &args.sim,
            train.env.clone(),
            train.num_envs,
            train.seed,
            options,
        )?))
    };
    let progress_bar = bar.clone();
    let mut progress = move |done: u64, _total: u64| {
        progress_bar.set_position(done);
        true
    };
    let report = {
        let mut tee = TeeSink(&mut sink, &mut tensorboard);
        let mut trainer = Trainer {
            config: train.clone(),
            algo: algo.as_mut(),
            sink: &mut tee,
            checkpoint_dir: Some(args.out.join("checkpoints")),
            progress: &mut progress,
            actors: None,
        };
        let env_ref: Option<&mut dyn gyro_learner::env::EnvSource> = env
            .as_mut()
            .map(|e| e.as_mut() as &mut dyn gyro_learner::env::EnvSource);
        trainer.run(dataset.as_ref(), env_ref, resume.as_deref())?
    };
    bar.finish_and_clear();
    std::fs::write(
        args.out.join("report.json"),
        serde_json::to_string_pretty(&report)?,
    )?;
    let title = format!(
        "{} · seed {} · {} offline + {} online steps",
        args.algo, args.seed, args.offline_steps, args.online_steps
    );
    std::fs::write(args.out.join("report.md"), report.to_table(&title))?;
    let curve: Vec<(f64, f64)> = sink
        .events
        .iter()
        .filter(|e| e.key == "eval/success_rate")
        .map(|e| (e.step as f64, e.value))
        .collect();
    crate::util::plot::learning_curve(
        &args.out.join("learning_curve.svg"),
        &curve,
        &format!("{} success rate", args.algo),
    )?;
    let mut policy = AlgoPolicy {
        algo: algo.as_mut(),
        rng: seeded(1),
        label: args.algo.clone(),
    };
    let traj = Scenario::by_name("step")?.rollout(&mut policy, |_| {})?;
    crate::util::plot::step_response(
        &args.out.join("step_response.svg"),
        &traj,
        &format!("step — {}", args.algo),
    )?;
    print!("{}", report.to_table(&title));
    println!("run directory: {}", args.out.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings(pairs: &[(&str, &str)]) -> Vec<(String, String)> {
        pairs
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect()
    }

    #[test]
    fn the_observation_setting_is_recorded_and_restored() {
        let raw = settings(&[("hidden", "16x2"), ("observation", "raw")]);
        assert_eq!(
            build_algorithm("sac", &raw, 0).unwrap().1[OBSERVATION_KEY],
            "raw"
        );

        let (mut built, json) =
            build_algorithm("sac", &settings(&[("hidden", "16x2")]), 0).unwrap();
        assert_eq!(json[OBSERVATION_KEY], "errors");
        let mut restored = algorithm_from_json("sac", &json).unwrap();
        // Same weights (saved and loaded) and the same encoding: the same actions.
        let dir = tempfile::tempdir().unwrap();
        built.save(dir.path()).unwrap();
        restored.load(dir.path()).unwrap();
        let obs = [1.0f32, 0.0, 0.1, 0.8, 0.6, -0.2, 0.5, -0.25, 0.3];
        let act = |algo: &mut Box<dyn Algorithm>| {
            let mut a = [0.0f32; 2];
            algo.act(&obs, &mut a, &mut seeded(3), false).unwrap();
            a
        };
        assert_eq!(act(&mut built), act(&mut restored));
        // Without the key (a run from before the setting) the same weights see the raw
        // observation and act otherwise.
        let mut plain_json = json.clone();
        plain_json.as_object_mut().unwrap().remove(OBSERVATION_KEY);
        let mut plain = algorithm_from_json("sac", &plain_json).unwrap();
        plain.load(dir.path()).unwrap();
        assert_ne!(act(&mut built), act(&mut plain));
    }

    #[test]
    fn a_bad_observation_setting_is_an_error() {
        let err = build_algorithm("td3", &settings(&[("observation", "angles")]), 0)
            .err()
            .unwrap();
        assert!(format!("{err:#}").contains("raw, errors"), "{err:#}");
        let mut json = build_algorithm("td3", &[], 0).unwrap().1;
        json.as_object_mut()
            .unwrap()
            .insert(OBSERVATION_KEY.into(), 3.into());
        assert!(algorithm_from_json("td3", &json).is_err());
    }
}
