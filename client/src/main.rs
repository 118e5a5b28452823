//! `gyroctl`: the thin client of the gyro services (links neither the simulator nor the learner).
//!
//! The simulator and learner services are not built yet, so this version has no commands; it
//! exists so the workspace has its final layout and the client's dependency rule is enforced.

use clap::Parser;

/// Thin client of the gyro simulator and learner services.
///
/// This version has no commands yet: the services it talks to (`gyro-server sim`,
/// `gyro-server learner`) arrive in a later version. Headless tools live in `gyro-server`
/// (`gyro-server --help`).
#[derive(Parser, Debug)]
#[command(name = "gyroctl", version, about, long_about)]
struct Cli {}

fn main() {
    let _ = Cli::parse();
    eprintln!("gyroctl has no commands yet: the gyro services are not built in this version (see `gyroctl --help`)");
    std::process::exit(2);
}
