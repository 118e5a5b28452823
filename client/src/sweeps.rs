//! `gyroctl sweeps start|show|stop|list`: sweeps on the learner (StartSweep, GetSweep, StopSweep,
//! ListSweeps). `show` and the end of `start --watch` print the comparison table as the server
//! computes it (the same digits as `gyro-server compare` on the same runs).

use std::io::Write;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::{Args, Subcommand};
use gyro_proto::learner::v1 as pb;
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::{json, Value};

use crate::{run_json, status_name, Client, Failure};

#[derive(Subcommand, Debug)]
pub enum SweepsCommand {
    /// Start a sweep from a sweep file (JSON; see the README's "Sweeps"); prints its id
    /// (`{"id": …, …}` with --json).
    Start(StartArgs),
    /// Show a sweep: its runs and the comparison so far.
    Show { id: String },
    /// Follow a sweep until every run ended (progress bar; JSON lines with --json), then print
    /// it with its table; exit 0 when every run finished.
    Watch {
        id: String,
        #[command(flatten)]
        follow: Follow,
    },
    /// Stop every run of a sweep that has not ended.
    Stop { id: String },
    /// List every sweep, newest first.
    List,
}

#[derive(Args, Debug)]
pub struct StartArgs {
    /// The sweep file.
    file: PathBuf,
    /// Follow the sweep until every run ended, then print its table (as `sweeps watch`).
    #[arg(long)]
    watch: bool,
    #[command(flatten)]
    follow: Follow,
}

/// How a watch follows a sweep.
#[derive(Args, Debug)]
pub struct Follow {
    /// Seconds between polls.
    #[arg(long, default_value_t = 2.0)]
    poll: f64,
    /// Keep reconnecting this long (seconds) when the learner goes away (a restart: the sweep's
    /// runs resume, and the watch goes on).
    #[arg(long, default_value_t = 120.0)]
    reconnect_for: f64,
}

fn counts_json(c: &Option<pb::SweepCounts>) -> Value {
    let c = (*c).unwrap_or_default();
    json!({"queued": c.queued, "running": c.running, "finished": c.finished,
           "failed": c.failed, "stopped": c.stopped})
}

/// The sweep as JSON, the same shape as the HTTP API's.
fn sweep_json(s: &pb::Sweep) -> Value {
    let mut v = json!({
        "id": s.id,
        "name": s.name,
        "status": s.status,
        "spec": serde_json::from_str::<Value>(&s.spec_json).unwrap_or(Value::Null),
        "execution": s.execution,
        "created_unix_ms": s.created_unix_ms,
        "updated_unix_ms": s.updated_unix_ms,
        "total_runs": s.total_runs,
        "counts": counts_json(&s.counts),
        "stop_requested": s.stop_requested,
    });
    if !s.runs.is_empty() {
        v["runs"] = s.runs.iter().map(run_json).collect();
    }
    if !s.comparison_json.is_empty() {
        v["comparison"] = serde_json::from_str(&s.comparison_json).unwrap_or(Value::Null);
    }
    v
}

fn counts_line(s: &pb::Sweep) -> String {
    let c = s.counts.unwrap_or_default();
    format!(
        "{} finished, {} running, {} queued, {} failed, {} stopped of {}",
        c.finished, c.running, c.queued, c.failed, c.stopped, s.total_runs
    )
}

fn print_sweep(s: &pb::Sweep) {
    println!("{}  {}  {}", s.id, s.name, s.status);
    println!("  execution: {}", s.execution);
    println!("  runs:      {}", counts_line(s));
    for r in &s.runs {
        let spec = r.spec.clone().unwrap_or_default();
        let mut settings: Vec<String> = spec
            .settings
            .iter()
            .map(|(k, v)| format!("{k}={v}"))
            .collect();
        settings.sort();
        println!(
            "  {:>4} {:<9} {:<9} {:>15} {:>7}  {} seed {}{}",
            r.sweep_index,
            r.id,
            status_name(r.status),
            format!("{}/{}", r.step, r.total_steps),
            r.final_success_rate
                .map_or("-".to_string(), |v| format!("{:.1}%", 100.0 * v)),
            spec.algo,
            spec.seed.unwrap_or(0),
            if r.worker.is_empty() {
                String::new()
            } else {
                format!(" (worker {})", r.worker)
            }
        );
    }
    if !s.comparison_markdown.is_empty() {
        println!();
        print!("{}", s.comparison_markdown);
    }
}

async fn get(client: &mut Client, id: &str) -> Result<pb::Sweep, Failure> {
    let req = client.request(pb::GetSweepRequest { id: id.to_string() });
    Ok(client.inner.get_sweep(req).await?.into_inner())
}

/// Polls the sweep until every run ended; prints progress, then the sweep. A learner that goes
/// away is reconnected to for up to `reconnect_for` seconds.
async fn watch(client: &mut Client, id: &str, follow: &Follow, json: bool) -> Result<(), Failure> {
    let (poll, reconnect_for) = (follow.poll, follow.reconnect_for);
    let bar = ProgressBar::hidden();
    if !json {
        bar.set_draw_target(indicatif::ProgressDrawTarget::stderr());
        bar.set_style(
            ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} runs ({elapsed}) {msg}")
                .expect("valid template")
                .progress_chars("=> "),
        );
        bar.set_prefix(id.to_string());
    }
    let poll = Duration::try_from_secs_f64(poll.max(0.1)).unwrap_or(Duration::from_secs(2));
    let mut last_counts = Value::Null;
    let mut down_since: Option<std::time::Instant> = None;
    let sweep = loop {
        let s = match get(client, id).await {
            Ok(s) => {
                down_since = None;
                s
            }
            Err(Failure::Other(e)) => {
                let since = *down_since.get_or_insert_with(std::time::Instant::now);
                if since.elapsed().as_secs_f64() > reconnect_for {
                    bar.abandon();
                    return Err(Failure::Other(e.context(format!(
                        "lost the learner for more than {reconnect_for} s"
                    ))));
                }
                if !json {
                    bar.set_message("learner unreachable, reconnecting…");
                }
                tokio::time::sleep(poll).await;
                if let Ok(c) = Client::connect(&client.url, None).await {
                    client.inner = c.inner;
                }
                continue;
            }
            Err(e) => return Err(e),
        };
        let c = s.counts.unwrap_or_default();
        let ended = c.finished + c.failed + c.stopped;
        if json {
            let counts = counts_json(&s.counts);
            if counts != last_counts {
                println!(
                    "{}",
                    json!({"id": s.id, "status": s.status, "counts": counts})
                );
                last_counts = counts;
            }
        } else {
            bar.set_length(s.total_runs as u64);
            bar.set_position(ended as u64);
            let steps: u64 = s.runs.iter().map(|r| r.step).sum();
            let total: u64 = s.runs.iter().map(|r| r.total_steps).sum();
            bar.set_message(format!(
                "{} running · {:.0} % of all updates",
                c.running,
                100.0 * steps as f64 / total.max(1) as f64
            ));
        }
        if matches!(s.status.as_str(), "finished" | "stopped") {
            break s;
        }
        tokio::time::sleep(poll).await;
    };
    bar.finish_and_clear();
    if json {
        println!("{}", sweep_json(&sweep));
    } else {
        print_sweep(&sweep);
    }
    let c = sweep.counts.unwrap_or_default();
    if sweep.status == "finished" && c.failed == 0 {
        Ok(())
    } else {
        Err(Failure::RunEnded(format!(
            "sweep {} {}: {}",
            sweep.id,
            sweep.status,
            counts_line(&sweep)
        )))
    }
}

pub async fn run(client: &mut Client, cmd: &SweepsCommand, json: bool) -> Result<(), Failure> {
    match cmd {
        SweepsCommand::Start(a) => {
            let text = std::fs::read_to_string(&a.file)
                .with_context(|| format!("cannot read the sweep file {}", a.file.display()))?;
            let req = client.request(pb::StartSweepRequest { spec_json: text });
            let sweep = client.inner.start_sweep(req).await?.into_inner();
            if json {
                println!("{}", sweep_json(&sweep));
            } else {
                println!(
                    "started {} ({}, {} runs, {})",
                    sweep.id, sweep.name, sweep.total_runs, sweep.execution
                );
            }
            if a.watch {
                std::io::stdout().flush().ok();
                return watch(client, &sweep.id, &a.follow, json).await;
            }
        }
        SweepsCommand::Show { id } => {
            let sweep = get(client, id).await?;
            if json {
                println!("{}", sweep_json(&sweep));
            } else {
                print_sweep(&sweep);
            }
        }
        SweepsCommand::Watch { id, follow } => return watch(client, id, follow, json).await,
        SweepsCommand::Stop { id } => {
            let req = client.request(pb::StopSweepRequest { id: id.clone() });
            let sweep = client.inner.stop_sweep(req).await?.into_inner();
            if json {
                println!("{}", sweep_json(&sweep));
            } else {
                println!("{} {}: {}", sweep.id, sweep.status, counts_line(&sweep));
            }
        }
        SweepsCommand::List => {
            let req = client.request(pb::ListSweepsRequest {});
            let sweeps = client.inner.list_sweeps(req).await?.into_inner().sweeps;
            if json {
                println!(
                    "{}",
                    json!({"sweeps": sweeps.iter().map(sweep_json).collect::<Vec<_>>()})
                );
            } else if sweeps.is_empty() {
                println!("no sweeps on {}", client.url);
            } else {
                println!(
                    "{:<10} {:<24} {:<9} {:<9} RUNS",
                    "ID", "NAME", "STATUS", "EXECUTION"
                );
                for s in &sweeps {
                    println!(
                        "{:<10} {:<24} {:<9} {:<9} {}",
                        s.id,
                        s.name,
                        s.status,
                        s.execution,
                        counts_line(s)
                    );
                }
            }
        }
    }
    Ok(())
}
