//! The process's log output: one subscriber for every command, on stderr (stdout carries the
//! commands' results), filtered by `RUST_LOG` (default `info`), as text or JSON lines.
//!
//! `--log-format text` (the default) writes tracing's human-readable lines, with ANSI colours
//! only when stderr is a terminal; `--log-format json` (or `GYRO_LOG_FORMAT=json`) writes one
//! JSON object per line (`timestamp`, `level`, `fields.message`, the event's other fields,
//! `target`, and the current spans), for log collectors.

use std::io::IsTerminal;

use clap::ValueEnum;
use tracing_subscriber::EnvFilter;

/// How log lines are written.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    /// Human-readable lines (coloured on a terminal).
    #[default]
    Text,
    /// One JSON object per line.
    Json,
}

/// Installs the global subscriber: `RUST_LOG` filtering (default `info`), on stderr, in
/// `format`. Call it once, first thing.
pub fn init(format: LogFormat) {
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    match format {
        LogFormat::Text => builder.with_ansi(std::io::stderr().is_terminal()).init(),
        LogFormat::Json => builder.json().with_ansi(false).init(),
    }
}
