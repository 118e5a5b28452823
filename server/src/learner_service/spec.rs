//! Run specs as the learner service takes them: the one orchestration's spec and plan
//! ([`gyro_learner::run`]), with the service's rule for dataset files — plain names under
//! `DATA/datasets/` only, so a client cannot make the server read any other file.

use std::path::{Path, PathBuf};

pub use gyro_learner::run::spec::{ACTORS, DATASET_EPISODES};
pub use gyro_learner::run::{Plan, RunSpec};

/// A dataset file name under `DATA/datasets/`.
pub fn dataset_file(data_dir: &Path, name: &str) -> Result<PathBuf, String> {
    let plain = !name.is_empty()
        && !name.starts_with('.')
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'));
    let known = || {
        format!(
            "dataset `{name}` is neither a preset ({}) nor a file in the server's datasets folder",
            gyro_learner::datagen::PRESETS.join(", ")
        )
    };
    if !plain {
        return Err(known());
    }
    let path = data_dir.join("datasets").join(name);
    if path.is_file() {
        Ok(path)
    } else {
        Err(known())
    }
}

/// Validates `spec` and fills its defaults, datasets resolved under `data_dir`. Errors are
/// messages for the client (INVALID_ARGUMENT / 400).
pub fn plan(spec: &RunSpec, data_dir: &Path) -> Result<Plan, String> {
    gyro_learner::run::plan(spec, &|name| dataset_file(data_dir, name))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_plain_names_in_the_datasets_folder_are_files() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("datasets")).unwrap();
        std::fs::write(dir.path().join("datasets/mine.safetensors"), b"x").unwrap();
        assert!(dataset_file(dir.path(), "mine.safetensors").is_ok());
        for bad in [
            "../etc/passwd",
            "/etc/passwd",
            ".hidden",
            "",
            "missing.safetensors",
        ] {
            let e = dataset_file(dir.path(), bad).unwrap_err();
            assert!(e.contains("neither a preset"), "{bad}: {e}");
        }
        let spec: RunSpec =
            serde_json::from_str(r#"{"algo":"bc","dataset":"../etc/passwd"}"#).unwrap();
        assert!(plan(&spec, dir.path())
            .err()
            .unwrap()
            .contains("neither a preset"));
    }
}
