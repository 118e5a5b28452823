//! A trained run's policy for serving and export: which of its checkpoints to use, and the
//! algorithm loaded from it.
//!
//! A run directory's `checkpoints/` holds `step-N/` (exact, for resuming: the algorithm, the
//! replay and the loop state) and `best/` (the policy of the best evaluation so far, with
//! `best.json`; the rule is [`BestRecord::beats`]: a higher success rate, ties broken by a lower
//! mean θ/φ MAE). [`select`] picks one:
//!
//! - [`Which::Best`] (the default): `best/`; a run without one (trained before `best/` existed,
//!   or stopped before its first evaluation) falls back to the latest `step-N/`, and the
//!   selection says so ([`Selected::which`] is then [`Which::Latest`]);
//! - [`Which::Latest`]: the newest `step-N/`.
//!
//! [`load`] rebuilds the algorithm `run.json` records (as [`super::load_trained`] does) and loads
//! the selected checkpoint into it. Failures are [`CheckpointError`]s, one variant per cause a
//! caller answers differently (no checkpoint yet; a damaged file; a run directory of another
//! version); they convert into [`LearnerError`] for `?` in the crate's functions.

use std::path::{Path, PathBuf};
use std::time::Duration;

use gyro_sim::EvalReport;

use crate::algo::Algorithm;
use crate::algos::registry;
use crate::error::LearnerError;
use crate::train::{
    checkpoint_is_final, latest_checkpoint, BestRecord, BEST_DIR, BEST_FILE, LOOP_FILE, REPLAY_FILE,
};

use super::execute::{checkpoint_step, RunFile};

/// Which checkpoint of a run acts.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum Which {
    /// The best evaluation's policy (`best/`), else the latest checkpoint.
    #[default]
    Best,
    /// The newest `step-N/` checkpoint.
    Latest,
}

impl Which {
    pub fn as_str(self) -> &'static str {
        match self {
            Which::Best => "best",
            Which::Latest => "latest",
        }
    }
}

impl std::fmt::Display for Which {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Which {
    type Err = String;

    fn from_str(s: &str) -> Result<Which, String> {
        match s.trim() {
            "best" => Ok(Which::Best),
            "latest" => Ok(Which::Latest),
            other => Err(format!(
                "unknown checkpoint `{other}` (best: the best evaluation's, else the latest; \
                 latest: the newest)"
            )),
        }
    }
}

/// The checkpoint [`select`] chose.
#[derive(Clone, Debug, PartialEq)]
pub struct Selected {
    /// Its directory.
    pub path: PathBuf,
    /// Which it is (a request for [`Which::Best`] answered by the latest says `Latest`).
    pub which: Which,
    /// The updates its policy had.
    pub updates: u64,
    /// Its evaluation: the one that made `best/` best; for the latest, the final evaluation when
    /// the latest checkpoint is the run's final one (`report.json`), else none.
    pub report: Option<EvalReport>,
}

/// Why a run's checkpoint cannot be selected or loaded.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// The run has written no checkpoint (yet).
    #[error("{} has no checkpoint yet", run.display())]
    NoCheckpoint { run: PathBuf },
    /// A file of the run or checkpoint is missing, unreadable, truncated or inconsistent.
    #[error("{}: {message}", path.display())]
    Corrupted { path: PathBuf, message: String },
    /// `run.json` (or the checkpoint's files) is of a format or algorithm this build does not
    /// know: written by another version.
    #[error("{}: {message} (written by another version?)", path.display())]
    OtherVersion { path: PathBuf, message: String },
}

impl From<CheckpointError> for LearnerError {
    fn from(e: CheckpointError) -> LearnerError {
        match e {
            CheckpointError::NoCheckpoint { .. } => LearnerError::Invalid(e.to_string()),
            CheckpointError::Corrupted { path, message } => LearnerError::BadFile { path, message },
            CheckpointError::OtherVersion { path, message } => LearnerError::BadFile {
                path,
                message: format!("{message} (written by another version?)"),
            },
        }
    }
}

fn corrupted(path: &Path, message: impl std::fmt::Display) -> CheckpointError {
    CheckpointError::Corrupted {
        path: path.to_path_buf(),
        message: message.to_string(),
    }
}

/// How long [`select`] waits for a `best/` being swapped (see `train.rs`: it is absent for the
/// instant between two renames).
const SWAP_WAIT: Duration = Duration::from_millis(500);

/// Chooses the checkpoint of the run directory `run_dir` that `which` names (see the module
/// docs for the fallback). Reads only small files (`best.json`, `loop.json`, `report.json`).
pub fn select(run_dir: &Path, which: Which) -> Result<Selected, CheckpointError> {
    let checkpoints = run_dir.join("checkpoints");
    if which == Which::Best {
        if let Some(selected) = select_best(&checkpoints)? {
            return Ok(selected);
        }
    }
    let path = latest_checkpoint(&checkpoints).ok_or_else(|| CheckpointError::NoCheckpoint {
        run: run_dir.to_path_buf(),
    })?;
    let updates = checkpoint_step(&path)
        .ok_or_else(|| corrupted(&path, "a checkpoint directory not named step-N"))?;
    let run = read_run(run_dir)?;
    let is_final = checkpoint_is_final(&path, &run.train).map_err(|e| corrupted(&path, e))?;
    let report_path = run_dir.join("report.json");
    let report = if is_final && report_path.is_file() {
        let text = std::fs::read_to_string(&report_path).map_err(|e| corrupted(&report_path, e))?;
        Some(serde_json::from_str(&text).map_err(|e| corrupted(&report_path, e))?)
    } else {
        None
    };
    Ok(Selected {
        path,
        which: Which::Latest,
        updates,
        report,
    })
}

/// `best/` when there is one; waits out a swap in progress.
fn select_best(checkpoints: &Path) -> Result<Option<Selected>, CheckpointError> {
    let dir = checkpoints.join(BEST_DIR);
    let swapping = checkpoints.join(".old-best");
    let deadline = std::time::Instant::now() + SWAP_WAIT;
    while !dir.is_dir() {
        if !swapping.exists() || std::time::Instant::now() >= deadline {
            return Ok(None);
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let record = BestRecord::read(&dir).map_err(|e| match e {
        LearnerError::Io { path, source } => corrupted(&path, source),
        LearnerError::BadFile { path, message } => corrupted(&path, message),
        other => corrupted(&dir.join(BEST_FILE), other),
    })?;
    Ok(Some(Selected {
        path: dir,
        which: Which::Best,
        updates: record.updates,
        report: Some(record.report),
    }))
}

/// `run.json`, or why it cannot be used.
fn read_run(run_dir: &Path) -> Result<RunFile, CheckpointError> {
    let path = run_dir.join("run.json");
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(CheckpointError::NoCheckpoint {
                run: run_dir.to_path_buf(),
            })
        }
        Err(e) => return Err(corrupted(&path, e)),
    };
    // A JSON value that is not a run file of this version is another version's; text that is
    // not JSON at all is a damaged file.
    let value: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| corrupted(&path, format!("not JSON: {e}")))?;
    serde_json::from_value(value).map_err(|e| CheckpointError::OtherVersion {
        path,
        message: format!("not a run file this version reads: {e}"),
    })
}

/// The algorithm's files of a checkpoint directory (everything but the replay, the loop state
/// and `best.json`), as (path relative to `dir` with `/` separators, full path), sorted.
pub fn policy_files(dir: &Path) -> Result<Vec<(String, PathBuf)>, CheckpointError> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).map_err(|e| corrupted(&d, e))? {
            let path = entry.map_err(|e| corrupted(&d, e))?.path();
            let rel = path
                .strip_prefix(dir)
                .map_err(|e| corrupted(&path, e))?
                .to_string_lossy()
                .replace('\\', "/");
            if path.is_dir() {
                stack.push(path);
            } else if ![REPLAY_FILE, LOOP_FILE, BEST_FILE].contains(&rel.as_str()) {
                out.push((rel, path));
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Bytes of a checkpoint's algorithm files ([`policy_files`]): what the loaded algorithm holds
/// in memory, about (weights, targets and optimizer moments).
pub fn policy_bytes(dir: &Path) -> Result<u64, CheckpointError> {
    policy_files(dir)?
        .iter()
        .map(|(_, p)| {
            std::fs::metadata(p)
                .map(|m| m.len())
                .map_err(|e| corrupted(p, e))
        })
        .sum()
}

/// Rebuilds the run's algorithm (`run.json`) and loads the `selected` checkpoint into it.
pub fn load_selected(
    run_dir: &Path,
    selected: &Selected,
) -> Result<(Box<dyn Algorithm>, RunFile), CheckpointError> {
    let run = read_run(run_dir)?;
    let run_json = run_dir.join("run.json");
    let mut algo = registry::from_recorded(&run.algo, &run.algo_config).map_err(|e| {
        CheckpointError::OtherVersion {
            path: run_json.clone(),
            message: format!("cannot build `{}` as it records: {e}", run.algo),
        }
    })?;
    algo.load(&selected.path).map_err(|e| match e {
        LearnerError::Io { path, source } => corrupted(&path, source),
        LearnerError::BadFile { path, message } => corrupted(&path, message),
        other => corrupted(&selected.path, other),
    })?;
    Ok((algo, run))
}

/// [`select`], then [`load_selected`]: the run's algorithm with the chosen checkpoint loaded.
/// Should `best/` be replaced between the two (a running run found a new best), the new one is
/// selected and loaded once more.
pub fn load(
    run_dir: &Path,
    which: Which,
) -> Result<(Box<dyn Algorithm>, RunFile, Selected), CheckpointError> {
    let selected = select(run_dir, which)?;
    match load_selected(run_dir, &selected) {
        Ok((algo, run)) => Ok((algo, run, selected)),
        Err(e) => {
            let again = select(run_dir, which)?;
            if again == selected {
                return Err(e);
            }
            let (algo, run) = load_selected(run_dir, &again)?;
            Ok((algo, run, again))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run::{execute, local_env, plan, RunDir, RunHooks, RunSpec};
    use crate::train::{MetricEvent, MetricSink};

    struct Nowhere;
    impl MetricSink for Nowhere {
        fn record(&mut self, _: &[MetricEvent]) -> crate::Result<()> {
            Ok(())
        }
    }

    fn train(dir: &Path, settings: &[(&str, &str)]) {
        let spec = RunSpec {
            algo: "bc".into(),
            dataset: Some("fl-noisy".into()),
            offline_steps: Some(40),
            settings: [
                ("hidden", "16x2"),
                ("batch_size", "16"),
                ("dataset_episodes", "4"),
                ("eval_trials", "2"),
                ("final_eval_trials", "2"),
                ("log_every", "10"),
            ]
            .iter()
            .chain(settings)
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect(),
            ..RunSpec::default()
        };
        let plan = plan(&spec, &|name| Err(format!("no file {name}"))).unwrap();
        let run_dir = RunDir::open(dir).unwrap();
        execute(
            &plan,
            &run_dir,
            RunHooks {
                sink: &mut Nowhere,
                progress: &mut |_, _| true,
                actors: None,
                env: &local_env,
                title_prefix: String::new(),
            },
        )
        .unwrap();
    }

    fn actions(algo: &mut dyn Algorithm) -> Vec<f32> {
        let obs: Vec<f32> = (0..27).map(|i| (i as f32 * 0.37).sin()).collect();
        let mut a = vec![0.0; 6];
        algo.act(&obs, &mut a, &mut crate::rng::seeded(0), false)
            .unwrap();
        a
    }

    #[test]
    fn best_and_latest_are_selected_loaded_and_refused_clearly() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("run");
        // Nothing yet: no checkpoint, for either choice.
        std::fs::create_dir_all(&dir).unwrap();
        for which in [Which::Best, Which::Latest] {
            let e = select(&dir, which).unwrap_err();
            assert!(
                matches!(e, CheckpointError::NoCheckpoint { .. }),
                "{which}: {e}"
            );
            assert!(e.to_string().contains("no checkpoint yet"), "{e}");
        }
        train(&dir, &[("eval_every", "10"), ("checkpoint_every", "20")]);

        let latest = select(&dir, Which::Latest).unwrap();
        assert_eq!((latest.which, latest.updates), (Which::Latest, 40));
        assert!(latest.path.ends_with("checkpoints/step-000000040"));
        // The final checkpoint carries the final evaluation.
        let final_report: EvalReport =
            serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap())
                .unwrap();
        assert_eq!(latest.report.as_ref(), Some(&final_report));
        let best = select(&dir, Which::Best).unwrap();
        assert_eq!(best.which, Which::Best);
        assert!(best.path.ends_with("checkpoints/best"));
        let record = BestRecord::read(&best.path).unwrap();
        assert_eq!(best.updates, record.updates);
        assert_eq!(best.report, Some(record.report));
        assert_eq!(Which::default(), Which::Best);
        assert_eq!("latest".parse::<Which>(), Ok(Which::Latest));
        assert!("newest".parse::<Which>().unwrap_err().contains("unknown"));

        // Loading gives the checkpoint's policy: the same actions as the step checkpoint
        // loaded by hand into a freshly built algorithm.
        let (mut algo, run, selected) = load(&dir, Which::Latest).unwrap();
        assert_eq!((run.algo.as_str(), selected.updates), ("bc", 40));
        let (mut by_hand, _, _) = crate::run::load_trained(&dir).unwrap();
        assert_eq!(actions(algo.as_mut()), actions(by_hand.as_mut()));
        let (mut best_algo, _, _) = load(&dir, Which::Best).unwrap();
        assert!(actions(best_algo.as_mut()).iter().all(|a| a.is_finite()));
        let files = policy_files(&latest.path).unwrap();
        assert!(!files.is_empty());
        assert!(files
            .iter()
            .all(|(n, _)| n != REPLAY_FILE && n != LOOP_FILE));
        assert!(policy_bytes(&latest.path).unwrap() > 0);

        // Without best/ (a run of an older version), best falls back to the latest and says so.
        let older = tmp.path().join("older");
        copy(&dir, &older);
        std::fs::remove_dir_all(older.join("checkpoints/best")).unwrap();
        let fallback = select(&older, Which::Best).unwrap();
        assert_eq!((fallback.which, fallback.updates), (Which::Latest, 40));

        // A truncated weight file: a Corrupted error naming it.
        let damaged = tmp.path().join("damaged");
        copy(&dir, &damaged);
        let (name, file) = policy_files(&damaged.join("checkpoints/best"))
            .unwrap()
            .into_iter()
            .find(|(n, _)| n.ends_with(".safetensors"))
            .unwrap();
        let bytes = std::fs::read(&file).unwrap();
        std::fs::write(&file, &bytes[..bytes.len() / 3]).unwrap();
        let e = load(&damaged, Which::Best).err().unwrap();
        assert!(matches!(e, CheckpointError::Corrupted { .. }), "{e}");
        assert!(e.to_string().contains(&name), "{e}");
        // A damaged best.json: Corrupted, naming it.
        std::fs::write(damaged.join("checkpoints/best/best.json"), "{").unwrap();
        let e = select(&damaged, Which::Best).unwrap_err();
        assert!(
            matches!(e, CheckpointError::Corrupted { .. }) && e.to_string().contains("best.json"),
            "{e}"
        );

        // run.json of another version: a field this build does not know the shape of, or an
        // algorithm it does not have.
        let other = tmp.path().join("other");
        copy(&dir, &other);
        let run_json = other.join("run.json");
        let mut v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&run_json).unwrap()).unwrap();
        v["train"] = serde_json::json!("v2");
        std::fs::write(&run_json, v.to_string()).unwrap();
        let e = load(&other, Which::Latest).err().unwrap();
        assert!(matches!(e, CheckpointError::OtherVersion { .. }), "{e}");
        assert!(e.to_string().contains("another version"), "{e}");
        let mut v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("run.json")).unwrap()).unwrap();
        v["algo"] = serde_json::json!("ppo9");
        std::fs::write(&run_json, v.to_string()).unwrap();
        let e = load(&other, Which::Best).err().unwrap();
        assert!(
            matches!(e, CheckpointError::OtherVersion { .. }) && e.to_string().contains("ppo9"),
            "{e}"
        );
        // The crate's error type takes them for `?`.
        let e: LearnerError = CheckpointError::NoCheckpoint { run: dir.clone() }.into();
        assert!(e.to_string().contains("no checkpoint yet"));
    }

    #[test]
    fn a_stopped_run_latest_has_no_report() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("run");
        train(&dir, &[("checkpoint_every", "20")]);
        // Drop the final checkpoint: the latest is then step 20, which is not final.
        std::fs::remove_dir_all(dir.join("checkpoints/step-000000040")).unwrap();
        let latest = select(&dir, Which::Latest).unwrap();
        assert_eq!(latest.updates, 20);
        assert_eq!(latest.report, None);
    }

    fn copy(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).unwrap();
        for entry in std::fs::read_dir(from).unwrap() {
            let path = entry.unwrap().path();
            let target = to.join(path.file_name().unwrap());
            if path.is_dir() {
                copy(&path, &target);
            } else {
                std::fs::copy(&path, &target).unwrap();
            }
        }
    }
}
