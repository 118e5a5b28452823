//! `gyro-server`: the gyroscope simulation-and-training server and its headless commands.

use clap::{Parser, Subcommand};
// The commands live in the library (src/lib.rs), which the fuzz targets and tests link too.
use gyro_server::commands::{
    act, algorithms, baselines, bench, card, compare, dataset, eval, export, health, rollout,
    simulate, sweep, train, up,
};
use gyro_server::util::logging::{self, LogFormat};
use gyro_server::{learner_service, sim_service};

/// The gyroscope simulation-and-training server.
///
/// Start here: `gyro-server up` runs everything on this machine. The other commands are headless
/// tools that print to stdout: one trajectory (`rollout`), the evaluation protocol (`eval`), and
/// throughput benchmarks (`bench`).
#[derive(Parser, Debug)]
#[command(name = "gyro-server", version, about, long_about)]
struct Cli {
    /// Log lines on stderr: text (coloured only on a terminal) or json (one object per line).
    /// `RUST_LOG` sets the level (default info).
    #[arg(
        long,
        value_enum,
        env = "GYRO_LOG_FORMAT",
        default_value_t = LogFormat::Text,
        global = true
    )]
    log_format: LogFormat,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Start the all-in-one server on this machine and print where to look.
    Up(up::UpArgs),
    /// Run one named scenario with a controller and print its trajectory (441 samples).
    Rollout(rollout::RolloutArgs),
    /// Evaluate a controller with the evaluation protocol (200 seeded trials) and print the metrics.
    Eval(eval::EvalArgs),
    /// Evaluate every classical controller (fl, pid, fl-i) on the nominal model and under
    /// `report` and `original-code` randomization, as one table.
    Baselines(baselines::BaselinesArgs),
    /// Generate an offline dataset (fl-expert, fl-noisy, random, mixed) as a safetensors file.
    Dataset(dataset::DatasetArgs),
    /// Serve the batched simulator over gRPC (gyro.sim.v1.Simulator, with health and reflection).
    Sim(sim_service::SimArgs),
    /// Serve the learner: runs, metrics and policies over gRPC (gyro.learner.v1.Learner) and HTTP
    /// (JSON API, Server-Sent Events, Prometheus /metrics, dashboard), with a SQLite run store.
    Learner(learner_service::LearnerArgs),
    /// Train a controller (offline on a dataset, then online in the simulator) into a run directory.
    Train(Box<train::TrainArgs>),
    /// Train a sweep file's runs on this machine (no server), then compare them.
    Sweep(sweep::SweepArgs),
    /// List the algorithms of this build, or one algorithm's settings with their defaults.
    Algorithms(algorithms::AlgorithmsArgs),
    /// Compare finished run directories: a table beside the report's TD3 and FL columns, learning
    /// curves and the KL-tracking plot.
    Compare(compare::CompareArgs),
    /// Measure throughput.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Export a trained run's deterministic policy as an ONNX file.
    Export(export::ExportArgs),
    /// Actions of a trained run's policy for observations given as JSON on stdin.
    Act(act::ActArgs),
    /// Step the batched simulator in process with actions from a .npy file and write every
    /// observation, reward and flag as .npy files (the reference for simulator clients).
    Simulate(simulate::SimulateArgs),
    /// A trained run's controller for models/: the ONNX file and its card (JSON, Markdown, step
    /// response) with its evaluation beside the classical controllers.
    Card(card::CardArgs),
    /// Probe a running server's health (gRPC health service, HTTP /healthz): exit status 0 when
    /// healthy, 1 when not. For container health checks.
    Health(health::HealthArgs),
}

fn main() -> std::process::ExitCode {
    gyro_server::util::memory::tune_allocator();
    // candle sizes each matmul's thread team from RAYON_NUM_THREADS. The learners' updates run
    // their independent parts on a helper thread (gyro_learner::algos::kit::fork), which
    // beats splitting every small matmul across cores (TRQAM 256×3 on 2 cores: 11.6 against
    // 6.4 updates/s, BENCHMARKS.md), so one thread per matmul is the default. Set before any
    // thread exists; the simulator's pools are sized explicitly and are not affected.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    let cli = Cli::parse();
    logging::init(cli.log_format);
    let result = match cli.command {
        Command::Up(args) => up::run(args),
        Command::Rollout(args) => rollout::run(args),
        Command::Eval(args) => eval::run(args),
        Command::Baselines(args) => baselines::run(args),
        Command::Bench(cmd) => bench::run(cmd),
        Command::Sim(args) => sim_service::run(args),
        Command::Learner(args) => learner_service::run(args),
        Command::Dataset(args) => dataset::run(args),
        Command::Train(args) => train::run(*args),
        Command::Sweep(args) => sweep::run(args),
        Command::Algorithms(args) => algorithms::run(args),
        Command::Compare(args) => compare::run(args),
        Command::Export(args) => export::run(args),
        Command::Act(args) => act::run(args),
        Command::Simulate(args) => simulate::run(args),
        Command::Card(args) => card::run(args),
        Command::Health(args) => return health::run(args),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            // A sweep worker the learner refused for good (see sweep_worker::WorkerEnd).
            if matches!(
                e.downcast_ref::<gyro_server::sweep_worker::WorkerEnd>(),
                Some(gyro_server::sweep_worker::WorkerEnd::Refused(_))
            ) {
                std::process::ExitCode::from(3)
            } else {
                std::process::ExitCode::from(2)
            }
        }
    }
}
