//! GetPolicy: a run's latest checkpoint as versioned files for remote actors — the algorithm's
//! weight files (not the replay or the loop state), its name and configuration, and the version
//! (the checkpoint's update count), or just "unchanged" when the caller already has it.

use super::error::ApiError;
use super::manager::Manager;
use gyro_learner::run::checkpoint_step;
use gyro_learner::run::checkpoints::policy_files;
use gyro_learner::run::RunFile;
use gyro_learner::train::latest_checkpoint;

/// The latest checkpoint's policy files (see GetPolicy).
pub struct PolicyFiles {
    pub algo: String,
    pub algo_config_json: String,
    pub version: u64,
    pub files: Vec<(String, Vec<u8>)>,
    pub unchanged: bool,
}

impl Manager {
    /// The latest checkpoint's algorithm files (GetPolicy). Blocking (reads files).
    pub fn policy(&self, id: &str, if_newer_than: u64) -> Result<PolicyFiles, ApiError> {
        let row = self.row(id)?;
        let dir = self.run_dir(id);
        let none = || ApiError::Conflict(format!("run {id} has no checkpoint yet"));
        let ckpt = latest_checkpoint(&dir.join("checkpoints")).ok_or_else(none)?;
        let version = checkpoint_step(&ckpt).ok_or_else(none)?;
        // A checkpoint exists, so run.json was written before it: failing to read it is a bug
        // or a storage failure.
        let run_file: RunFile = serde_json::from_str(
            &std::fs::read_to_string(dir.join("run.json")).map_err(ApiError::internal)?,
        )
        .map_err(ApiError::internal)?;
        let mut out = PolicyFiles {
            algo: row.spec.algo.clone(),
            algo_config_json: run_file.algo_config.to_string(),
            version,
            files: vec![],
            unchanged: if_newer_than > 0 && version <= if_newer_than,
        };
        if out.unchanged {
            return Ok(out);
        }
        for (name, path) in policy_files(&ckpt).map_err(ApiError::internal)? {
            out.files
                .push((name, std::fs::read(&path).map_err(ApiError::internal)?));
        }
        Ok(out)
    }
}
