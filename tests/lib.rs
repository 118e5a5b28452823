//! Helpers shared by the cross-process integration tests: locating (and if needed building) the
//! real `gyro-server` binary the tests start.

use std::path::PathBuf;
use std::process::Command;

/// The workspace's `gyro-server` binary in the profile the tests were built with, built first.
pub fn gyro_server_binary() -> PathBuf {
    let workspace = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace.join("target"));
    let profile = if cfg!(debug_assertions) {
        "debug"
    } else {
        "release"
    };
    let mut build = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()));
    build.current_dir(&workspace).args([
        "build",
        "-q",
        "-p",
        "gyro-server",
        "--bin",
        "gyro-server",
    ]);
    if profile == "release" {
        build.arg("--release");
    }
    let status = build.status().expect("cargo runs");
    assert!(status.success(), "building gyro-server failed");
    target.join(profile).join("gyro-server")
}
