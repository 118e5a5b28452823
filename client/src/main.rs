//! `gyroctl`: the thin client of the gyro services. It links the protocol crate only (never the
//! simulator or the learner) and talks gRPC to `gyro-server learner` (or `gyro-server up`).
//!
//! Exit status: 0 on success (for `runs watch`: the run finished; `sweeps start --watch`: every
//! run finished), 1 when the server refused the
//! call (the gRPC code and message are printed) or the watched run failed or was stopped, 2 for
//! usage errors and when the server cannot be reached.

mod actor;
mod sim_bench;
mod sweeps;

use std::collections::HashMap;
use std::io::Write;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use gyro_proto::learner::v1 as pb;
use gyro_proto::learner::v1::learner_client::LearnerClient;
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::{json, Value};
use tonic::metadata::MetadataValue;
use tonic::transport::{Channel, Endpoint};
use tonic::{Code, Request, Status};

/// Thin client of the gyro learner service: start, stop, list, show and watch training runs.
///
/// Talks gRPC to `gyro-server learner` or `gyro-server up` (default http://127.0.0.1:50052).
/// Every command takes `--json` for machine-readable output.
#[derive(Parser, Debug)]
#[command(name = "gyroctl", version, about, long_about)]
struct Cli {
    /// The learner's gRPC address.
    #[arg(
        long,
        env = "GYRO_LEARNER",
        default_value = "http://127.0.0.1:50052",
        global = true
    )]
    learner: String,
    /// Bearer token, when the server was started with --token.
    #[arg(long, env = "GYRO_TOKEN", hide_env_values = true, global = true)]
    token: Option<String>,
    /// Print JSON instead of text.
    #[arg(long, global = true)]
    json: bool,
    /// A simulator's gRPC address (for `sim` commands).
    #[arg(
        long,
        env = "GYRO_SIM",
        default_value = "http://127.0.0.1:50051",
        global = true
    )]
    sim: String,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Training runs on the learner.
    #[command(subcommand)]
    Runs(RunsCommand),
    /// Sweeps: many runs of one experiment from a sweep file, compared as they train.
    #[command(subcommand)]
    Sweeps(sweeps::SweepsCommand),
    /// Simulator servers (`gyro-server sim`).
    #[command(subcommand)]
    Sim(SimCommand),
    /// A remote actor: steps envs on the --sim server with the run's actions (Act) and streams
    /// the transitions into the run's replay (PushTransitions; the run needs actors=remote).
    Actor(actor::ActorArgs),
}

#[derive(Subcommand, Debug)]
enum SimCommand {
    /// Remote stepping throughput over a pipelined session (env steps per second).
    Bench(sim_bench::SimBenchArgs),
}

#[derive(Subcommand, Debug)]
enum RunsCommand {
    /// Start a run; prints it (`{"id": …, …}` with --json).
    Start(StartArgs),
    /// Stop a queued or running run (waits up to 10 s for it to stop).
    Stop { id: String },
    /// Show one run.
    Show { id: String },
    /// List every run, newest first.
    List,
    /// Follow a run's metrics until it ends, with a progress bar (JSON lines with --json).
    Watch(WatchArgs),
    /// Print a run's stored metric events.
    Metrics {
        id: String,
        /// Only this key (repeatable).
        #[arg(long)]
        key: Vec<String>,
    },
    /// Export a run's trained policy as an ONNX file (ExportPolicy).
    Export(ExportArgs),
    /// Actions of a run's policy for observations (Act): the live policy of a running run, else
    /// its best checkpoint's.
    Act(ActArgs),
}

#[derive(Args, Debug)]
struct ExportArgs {
    id: String,
    /// Where to write the file (`-`: stdout).
    #[arg(short, long, value_name = "FILE")]
    output: String,
    /// best (the best evaluation's checkpoint, else the latest) or latest.
    #[arg(long, default_value = "best")]
    checkpoint: String,
    /// File format.
    #[arg(long, default_value = "onnx")]
    format: String,
}

#[derive(Args, Debug)]
struct ActArgs {
    id: String,
    /// Observations as JSON: rows of 9 numbers (`[[…], …]`) or N × 9 numbers in one array; `-`
    /// reads them from stdin.
    #[arg(long, value_name = "JSON|-")]
    observations: String,
    /// live (a running run's current policy), best or latest; default: live while the run
    /// runs, else best.
    #[arg(long, default_value = "")]
    checkpoint: String,
    /// Add the live policy's exploration noise.
    #[arg(long)]
    explore: bool,
}

#[derive(Args, Debug)]
struct StartArgs {
    /// Algorithm, as the server's registry names it (`gyro-server algorithms`; bc, qam, trqam,
    /// fql, sac, td3, parpi, td3bc).
    #[arg(long)]
    algo: String,
    /// Offline data: a preset (fl-expert, fl-noisy, random, mixed) or a file in the server's
    /// datasets folder.
    #[arg(long)]
    dataset: Option<String>,
    /// Updates on the dataset (server default: 10000 with a dataset, else 0).
    #[arg(long)]
    offline_steps: Option<u64>,
    /// Batched environment steps online after the offline phase (server default: 0).
    #[arg(long)]
    online_steps: Option<u64>,
    #[arg(long)]
    seed: Option<u64>,
    /// Settings KEY=VALUE (loop keys such as batch_size, eval_every, checkpoint_every, the
    /// algorithm's keys such as hidden=16x2, and dataset_episodes).
    #[arg(long = "set", value_name = "KEY=VALUE", num_args = 1..)]
    settings: Vec<String>,
    /// Domain randomization of the online environment and of every evaluation: none, report or
    /// original-code (the same as `--env '{"randomization": "PRESET"}'`).
    #[arg(long, value_name = "PRESET")]
    randomization: Option<String>,
    /// Environment fields as a JSON object (randomization, friction, disk_variation, …) over the
    /// dataset's environment or the nominal model.
    #[arg(long, value_name = "JSON")]
    env: Option<String>,
    /// Watch the run after starting it.
    #[arg(long)]
    watch: bool,
}

#[derive(Args, Debug)]
struct WatchArgs {
    id: String,
    /// Resume after this sequence number.
    #[arg(long, default_value_t = 0)]
    after: u64,
    /// Keep reconnecting this long (seconds) when the connection to the learner drops.
    #[arg(long, default_value_t = 60.0)]
    reconnect_for: f64,
}

/// Why a command failed, and the exit status that says so.
enum Failure {
    /// The server answered with an error status (exit 1).
    Server(Status),
    /// A watched run ended without finishing (exit 1).
    RunEnded(String),
    /// Anything else: bad arguments, no connection (exit 2).
    Other(anyhow::Error),
}

impl From<Status> for Failure {
    fn from(s: Status) -> Self {
        if is_connection_error(&s) {
            Failure::Other(anyhow::anyhow!("cannot reach the learner: {}", s.message()))
        } else {
            Failure::Server(s)
        }
    }
}

impl From<anyhow::Error> for Failure {
    fn from(e: anyhow::Error) -> Self {
        Failure::Other(e)
    }
}

/// The connection failed or dropped (the server never answers these codes itself): worth a
/// reconnect while watching, "cannot reach" otherwise.
fn is_connection_error(s: &Status) -> bool {
    matches!(
        s.code(),
        Code::Unavailable | Code::Unknown | Code::Cancelled
    )
}

struct Client {
    inner: LearnerClient<Channel>,
    token: Option<MetadataValue<tonic::metadata::Ascii>>,
    url: String,
}

impl Client {
    async fn connect(url: &str, token: Option<&str>) -> anyhow::Result<Client> {
        let token = token
            .map(|t| {
                MetadataValue::try_from(format!("Bearer {t}"))
                    .context("--token must be printable ASCII")
            })
            .transpose()?;
        let channel = Endpoint::from_shared(url.to_string())
            .with_context(|| format!("`{url}` is not a URL (e.g. http://127.0.0.1:50052)"))?
            .connect_timeout(Duration::from_secs(5))
            .connect()
            .await
            .with_context(|| format!("cannot reach the learner at {url}"))?;
        Ok(Client {
            inner: LearnerClient::new(channel).max_decoding_message_size(64 << 20),
            token,
            url: url.to_string(),
        })
    }

    fn request<T>(&self, msg: T) -> Request<T> {
        let mut r = Request::new(msg);
        if let Some(t) = &self.token {
            r.metadata_mut().insert("authorization", t.clone());
        }
        r
    }
}

fn status_name(s: i32) -> &'static str {
    match pb::RunStatus::try_from(s).unwrap_or(pb::RunStatus::Unspecified) {
        pb::RunStatus::Queued => "queued",
        pb::RunStatus::Running => "running",
        pb::RunStatus::Finished => "finished",
        pb::RunStatus::Failed => "failed",
        pb::RunStatus::Stopped => "stopped",
        pb::RunStatus::Unspecified => "unknown",
    }
}

fn is_terminal(run: &pb::Run) -> bool {
    matches!(status_name(run.status), "finished" | "failed" | "stopped")
}

fn number(v: f64) -> Value {
    serde_json::Number::from_f64(v).map_or(Value::Null, Value::Number)
}

/// The run as JSON, the same shape as the HTTP API's.
fn run_json(r: &pb::Run) -> Value {
    let spec = r.spec.clone().unwrap_or_default();
    let settings: serde_json::Map<String, Value> = spec
        .settings
        .iter()
        .map(|(k, v)| (k.clone(), Value::String(v.clone())))
        .collect();
    let mut v = json!({
        "id": r.id,
        "spec": {
            "algo": spec.algo,
            "dataset": if spec.dataset.is_empty() { Value::Null } else { Value::String(spec.dataset) },
            "offline_steps": spec.offline_steps,
            "online_steps": spec.online_steps,
            "seed": spec.seed,
            "settings": settings,
        },
        "status": status_name(r.status),
        "created_unix_ms": r.created_unix_ms,
        "updated_unix_ms": r.updated_unix_ms,
        "error": if r.error.is_empty() { Value::Null } else { Value::String(r.error.clone()) },
        "step": r.step,
        "total_steps": r.total_steps,
        "last_seq": r.last_seq,
        "resumes": r.resumes,
        "stop_requested": r.stop_requested,
        "final_success_rate": r.final_success_rate.map(number),
        "sweep": if r.sweep_id.is_empty() { Value::Null } else { json!({"id": r.sweep_id, "index": r.sweep_index}) },
        "external": r.external,
        "worker": if r.worker.is_empty() { Value::Null } else { Value::String(r.worker.clone()) },
    });
    if let Some(a) = &r.actors {
        v["actors"] = json!({
            "mode": a.mode,
            "act_requests": a.act_requests,
            "act_rows": a.act_rows,
            "transitions_accepted": a.transitions_accepted,
            "transitions_rejected": a.transitions_rejected,
            "open_streams": a.open_streams,
            "last_push_unix_ms": a.last_push_unix_ms,
        });
    }
    if !r.sims.is_empty() {
        v["sims"] = json!({
            "servers": r.sims.iter().map(|s| json!({
                "url": s.url, "state": s.state, "failures": s.failures, "shards": s.shards,
            })).collect::<Vec<_>>(),
            "up": r.sims.iter().filter(|s| s.state == "connected").count(),
            "waiting": r.sims_waiting,
        });
    }
    v
}

fn event_json(e: &pb::MetricEvent) -> Value {
    json!({"seq": e.seq, "key": e.key, "value": number(e.value), "step": e.step, "time": number(e.time)})
}

fn print_run(r: &pb::Run, json: bool) {
    if json {
        println!("{}", run_json(r));
        return;
    }
    let spec = r.spec.clone().unwrap_or_default();
    println!("{}  {}", r.id, status_name(r.status));
    println!("  algo:      {}", spec.algo);
    println!(
        "  dataset:   {}",
        if spec.dataset.is_empty() {
            "none"
        } else {
            &spec.dataset
        }
    );
    println!(
        "  budget:    {} offline + {} online steps, seed {}",
        spec.offline_steps.unwrap_or(0),
        spec.online_steps.unwrap_or(0),
        spec.seed.unwrap_or(0)
    );
    if !spec.settings.is_empty() {
        let mut s: Vec<_> = spec
            .settings
            .iter()
            .map(|(k, v)| format!("{k}={v}"))
            .collect();
        s.sort();
        println!("  settings:  {}", s.join(" "));
    }
    println!(
        "  progress:  {}/{} updates, {} metric events",
        r.step, r.total_steps, r.last_seq
    );
    if let Some(rate) = r.final_success_rate {
        println!("  success:   {:.1} %", 100.0 * rate);
    }
    if r.resumes > 0 {
        println!("  resumed:   {} times", r.resumes);
    }
    if r.stop_requested {
        println!("  stopping:  requested");
    }
    if let Some(a) = &r.actors {
        println!(
            "  actors:    {} · {} Act calls ({} rows) · {} transitions pushed, {} rejected, {} streams open",
            a.mode,
            a.act_requests,
            a.act_rows,
            a.transitions_accepted,
            a.transitions_rejected,
            a.open_streams
        );
    }
    for s in &r.sims {
        println!(
            "  sim:       {} {} (shards {:?}, {} failures)",
            s.url, s.state, s.shards, s.failures
        );
    }
    if r.sims_waiting {
        println!("  sim:       waiting for a healthy sim server");
    }
    if !r.error.is_empty() {
        println!("  error:     {}", r.error);
    }
}

/// The run spec's `env_json`: the `--env` object with `--randomization` over it ("" for none).
fn env_json(env: Option<&str>, randomization: Option<&str>) -> anyhow::Result<String> {
    let mut fields: serde_json::Map<String, serde_json::Value> = match env {
        Some(json) => serde_json::from_str(json).context("--env must be a JSON object")?,
        None => serde_json::Map::new(),
    };
    if let Some(preset) = randomization {
        fields.insert("randomization".into(), preset.into());
    }
    Ok(if fields.is_empty() {
        String::new()
    } else {
        serde_json::Value::Object(fields).to_string()
    })
}

fn parse_settings(settings: &[String]) -> anyhow::Result<HashMap<String, String>> {
    settings
        .iter()
        .map(|s| {
            s.split_once('=')
                .map(|(k, v)| (k.trim().to_string(), v.trim().to_string()))
                .with_context(|| format!("setting `{s}` is not KEY=VALUE"))
        })
        .collect()
}

/// Follows a run until it ends, reconnecting (resuming after the last sequence number seen) when
/// the learner goes away for less than `reconnect_for`.
async fn watch(
    cli: &Cli,
    id: &str,
    after: u64,
    reconnect_for: f64,
    json: bool,
) -> Result<(), Failure> {
    let bar = ProgressBar::hidden();
    if !json {
        bar.set_draw_target(indicatif::ProgressDrawTarget::stderr());
        bar.set_style(
            ProgressStyle::with_template(
                "{prefix} [{bar:30}] {pos}/{len} updates ({elapsed}) {msg}",
            )
            .expect("valid template")
            .progress_chars("=> "),
        );
        bar.set_prefix(id.to_string());
    }
    let mut last = after;
    let mut latest: HashMap<String, f64> = HashMap::new();
    let mut last_run: Option<pb::Run> = None;
    let mut down_since: Option<Instant> = None;
    loop {
        let attempt = async {
            let mut client = Client::connect(&cli.learner, cli.token.as_deref())
                .await
                .map_err(Failure::Other)?;
            let req = client.request(pb::WatchRunRequest {
                id: id.to_string(),
                after_seq: last,
                follow: true,
                keys: vec![],
            });
            let mut stream = client.inner.watch_run(req).await?.into_inner();
            down_since = None;
            while let Some(msg) = stream.message().await? {
                match msg.item {
                    Some(pb::watch_run_response::Item::Event(e)) => {
                        last = last.max(e.seq);
                        if json {
                            println!("{}", json!({ "event": event_json(&e) }));
                        } else {
                            bar.set_position(e.step.max(bar.position()));
                            latest.insert(e.key.clone(), e.value);
                            let show = [
                                "eval/success_rate",
                                "train/bc_loss",
                                "train/critic_loss",
                                "trqam/lambda",
                            ]
                            .iter()
                            .filter_map(|k| latest.get(*k).map(|v| format!("{k} {v:.4}")))
                            .collect::<Vec<_>>()
                            .join(" · ");
                            bar.set_message(show);
                        }
                    }
                    Some(pb::watch_run_response::Item::Run(r)) => {
                        if json {
                            println!("{}", json!({ "run": run_json(&r) }));
                        } else {
                            bar.set_length(r.total_steps);
                            bar.set_position(r.step.max(bar.position()));
                        }
                        last_run = Some(r);
                    }
                    None => {}
                }
            }
            // The server ends the stream after the run's terminal state, or when it shuts down.
            Ok::<bool, Failure>(last_run.as_ref().is_some_and(is_terminal))
        }
        .await;
        match attempt {
            Ok(true) => break,
            // The stream ended before the run did (server shutting down): reconnect.
            Ok(false) => {}
            Err(Failure::Server(s)) if !is_connection_error(&s) => {
                bar.abandon();
                return Err(Failure::Server(s));
            }
            Err(Failure::RunEnded(m)) => return Err(Failure::RunEnded(m)),
            Err(e) => {
                let since = *down_since.get_or_insert_with(Instant::now);
                if since.elapsed().as_secs_f64() > reconnect_for {
                    bar.abandon();
                    return Err(match e {
                        Failure::Server(s) => Failure::Other(anyhow::anyhow!(
                            "lost the learner at {} for more than {reconnect_for} s: {}",
                            cli.learner,
                            s.message()
                        )),
                        other => other,
                    });
                }
                if !json {
                    bar.set_message(format!(
                        "learner unreachable, reconnecting… (after seq {last})"
                    ));
                }
            }
        }
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
    bar.finish_and_clear();
    let run = last_run.expect("a terminal run ends the loop");
    if !json {
        let mut keys: Vec<_> = latest.iter().collect();
        keys.sort_by(|a, b| a.0.cmp(b.0));
        println!(
            "{} {} at {}/{} updates",
            run.id,
            status_name(run.status),
            run.step,
            run.total_steps
        );
        for (k, v) in keys {
            println!("  {k} = {v}");
        }
        if !run.error.is_empty() {
            println!("  error: {}", run.error);
        }
    }
    match status_name(run.status) {
        "finished" => Ok(()),
        other => Err(Failure::RunEnded(format!("run {} {other}", run.id))),
    }
}

async fn execute(cli: &Cli) -> Result<(), Failure> {
    let json = cli.json;
    let cmd = match &cli.command {
        Command::Runs(cmd) => cmd,
        Command::Sim(SimCommand::Bench(args)) => {
            return Ok(sim_bench::run(&cli.sim, args, json).await?)
        }
        Command::Actor(args) => {
            let mut client = Client::connect(&cli.learner, cli.token.as_deref()).await?;
            return actor::run(&mut client, &cli.sim, args, json).await;
        }
        Command::Sweeps(cmd) => {
            let mut client = Client::connect(&cli.learner, cli.token.as_deref()).await?;
            return sweeps::run(&mut client, cmd, json).await;
        }
    };
    if let RunsCommand::Watch(w) = cmd {
        return watch(cli, &w.id, w.after, w.reconnect_for, json).await;
    }
    let mut client = Client::connect(&cli.learner, cli.token.as_deref()).await?;
    match cmd {
        RunsCommand::Start(a) => {
            let spec = pb::RunSpec {
                algo: a.algo.clone(),
                dataset: a.dataset.clone().unwrap_or_default(),
                offline_steps: a.offline_steps,
                online_steps: a.online_steps,
                seed: a.seed,
                settings: parse_settings(&a.settings)?,
                env_json: env_json(a.env.as_deref(), a.randomization.as_deref())?,
            };
            let req = client.request(pb::StartRunRequest { spec: Some(spec) });
            let run = client.inner.start_run(req).await?.into_inner();
            if json {
                println!("{}", run_json(&run));
            } else {
                println!(
                    "started {} ({}, {})",
                    run.id,
                    a.algo,
                    status_name(run.status)
                );
            }
            if a.watch {
                std::io::stdout().flush().ok();
                return watch(cli, &run.id, 0, 60.0, json).await;
            }
        }
        RunsCommand::Stop { id } => {
            let req = client.request(pb::StopRunRequest { id: id.clone() });
            let run = client.inner.stop_run(req).await?.into_inner();
            print_run(&run, json);
        }
        RunsCommand::Show { id } => {
            let req = client.request(pb::GetRunRequest { id: id.clone() });
            let run = client.inner.get_run(req).await?.into_inner();
            print_run(&run, json);
        }
        RunsCommand::List => {
            let req = client.request(pb::ListRunsRequest {});
            let runs = client.inner.list_runs(req).await?.into_inner().runs;
            if json {
                println!(
                    "{}",
                    json!({"runs": runs.iter().map(run_json).collect::<Vec<_>>()})
                );
            } else if runs.is_empty() {
                println!("no runs on {}", client.url);
            } else {
                println!(
                    "{:<10} {:<8} {:<10} {:<10} {:>17} {:>8}",
                    "ID", "ALGO", "DATASET", "STATUS", "UPDATES", "SUCCESS"
                );
                for r in &runs {
                    let spec = r.spec.clone().unwrap_or_default();
                    println!(
                        "{:<10} {:<8} {:<10} {:<10} {:>17} {:>8}",
                        r.id,
                        spec.algo,
                        if spec.dataset.is_empty() {
                            "-"
                        } else {
                            &spec.dataset
                        },
                        status_name(r.status),
                        format!("{}/{}", r.step, r.total_steps),
                        r.final_success_rate
                            .map_or("-".to_string(), |s| format!("{:.1}%", 100.0 * s)),
                    );
                }
            }
        }
        RunsCommand::Metrics { id, key } => {
            let req = client.request(pb::WatchRunRequest {
                id: id.clone(),
                after_seq: 0,
                follow: false,
                keys: key.clone(),
            });
            let mut stream = client.inner.watch_run(req).await?.into_inner();
            let mut events = vec![];
            while let Some(msg) = stream.message().await? {
                if let Some(pb::watch_run_response::Item::Event(e)) = msg.item {
                    events.push(e);
                }
            }
            if json {
                println!(
                    "{}",
                    json!({"run": id, "events": events.iter().map(event_json).collect::<Vec<_>>()})
                );
            } else {
                println!("{:>6} {:>9} {:<28} VALUE", "SEQ", "STEP", "KEY");
                for e in &events {
                    println!("{:>6} {:>9} {:<28} {}", e.seq, e.step, e.key, e.value);
                }
            }
        }
        RunsCommand::Export(a) => {
            let req = client.request(pb::ExportPolicyRequest {
                run_id: a.id.clone(),
                checkpoint: a.checkpoint.clone(),
                format: a.format.clone(),
            });
            let file = client.inner.export_policy(req).await?.into_inner();
            write_output(&a.output, &file.model)?;
            let to_stdout = a.output == "-";
            if json && !to_stdout {
                let metadata: Value =
                    serde_json::from_str(&file.metadata_json).unwrap_or(Value::Null);
                println!(
                    "{}",
                    json!({
                        "run_id": a.id, "file": a.output, "bytes": file.model.len(),
                        "format": file.format, "checkpoint": file.checkpoint,
                        "updates": file.updates, "algo": file.algo,
                        "file_name": file.file_name, "metadata": metadata,
                    })
                );
            } else {
                eprintln!(
                    "{} {} checkpoint at {} updates ({}) → {} ({} bytes, {})",
                    a.id,
                    file.checkpoint,
                    file.updates,
                    file.algo,
                    if to_stdout { "stdout" } else { &a.output },
                    file.model.len(),
                    file.format
                );
            }
        }
        RunsCommand::Act(a) => {
            let observations = read_observations(&a.observations)?;
            let rows = observations.len() / 9;
            let req = client.request(pb::ActRequest {
                run_id: a.id.clone(),
                observations,
                explore: a.explore,
                checkpoint: a.checkpoint.clone(),
            });
            let acted = client.inner.act(req).await?.into_inner();
            let actions: Vec<Value> = acted
                .actions
                .chunks(2)
                .map(|r| json!(r.iter().map(|&v| number(v as f64)).collect::<Vec<_>>()))
                .collect();
            if json {
                println!(
                    "{}",
                    json!({
                        "run_id": acted.run_id, "actions": actions,
                        "policy_version": acted.policy_version, "checkpoint": acted.checkpoint,
                        "success_rate": acted.success_rate.map(number),
                    })
                );
            } else {
                eprintln!(
                    "{} {} policy at {} updates{}: {rows} rows",
                    acted.run_id,
                    acted.checkpoint,
                    acted.policy_version,
                    acted
                        .success_rate
                        .map_or(String::new(), |s| format!(" (success {:.1} %)", 100.0 * s))
                );
                for r in acted.actions.chunks(2) {
                    println!("{} {}", r[0], r[1]);
                }
            }
        }
        RunsCommand::Watch(_) => unreachable!("handled above"),
    }
    Ok(())
}

/// Observations from `--observations`: JSON text, or `-` for stdin; rows of 9 or one flat
/// array. Shapes are the server's to check (it says what is wrong with them).
fn read_observations(arg: &str) -> anyhow::Result<Vec<f32>> {
    let text = if arg.trim() == "-" {
        let mut t = String::new();
        std::io::Read::read_to_string(&mut std::io::stdin(), &mut t)
            .context("cannot read observations from stdin")?;
        t
    } else {
        arg.to_string()
    };
    let value: Value = serde_json::from_str(text.trim())
        .context("--observations must be JSON: [[9 numbers], …] or [N × 9 numbers]")?;
    let Value::Array(items) = value else {
        anyhow::bail!("--observations must be a JSON array");
    };
    let mut out = Vec::new();
    for (i, item) in items.iter().enumerate() {
        match item {
            Value::Array(row) => {
                for v in row {
                    out.push(v.as_f64().with_context(|| {
                        format!("observation row {i} holds a value that is not a number: {v}")
                    })? as f32);
                }
            }
            v => out.push(
                v.as_f64()
                    .with_context(|| format!("observation {i} is not a number: {v}"))?
                    as f32,
            ),
        }
    }
    Ok(out)
}

/// Writes `bytes` to `path` (through a temporary file renamed into place), or to stdout for `-`.
fn write_output(path: &str, bytes: &[u8]) -> anyhow::Result<()> {
    if path == "-" {
        let mut out = std::io::stdout().lock();
        out.write_all(bytes).context("cannot write to stdout")?;
        return out.flush().context("cannot write to stdout");
    }
    let target = std::path::Path::new(path);
    let tmp = target.with_extension("part");
    std::fs::write(&tmp, bytes).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, target).with_context(|| format!("cannot write {}", target.display()))
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let runtime = match tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
    {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: cannot start the async runtime: {e}");
            return ExitCode::from(2);
        }
    };
    match runtime.block_on(execute(&cli)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(Failure::Server(s)) => {
            eprintln!("error: {:?}: {}", s.code(), s.message());
            ExitCode::from(1)
        }
        Err(Failure::RunEnded(m)) => {
            eprintln!("{m}");
            ExitCode::from(1)
        }
        Err(Failure::Other(e)) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}
