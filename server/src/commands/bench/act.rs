//! `bench act`: latency and throughput of a learner's Act (REST `POST /api/runs/{id}/act`, or
//! gRPC `Act` with `--grpc`) on loopback.
//!
//! `--connections` connections (keep-alive HTTP/1.1, or one HTTP/2 channel each) each send one
//! request of `--rows` observation rows at a time (closed loop) for `--seconds` after a 1 s
//! warm-up (which also loads the policy into the server's cache). Every answer is checked: a
//! non-2xx status, a gRPC error or an action count that is not rows × 2 is an error. Reported:
//! requests, errors, requests/s, rows/s and latency percentiles (p50, p90, p99, max; nearest
//! rank), with which policy answered (`live`, `best`, `latest`) and its update count.
//!
//! Only loopback targets are accepted, as for `bench http`.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, ensure, Context};
use clap::Args;
use gyro_proto::learner::v1 as pb;
use gyro_proto::learner::v1::learner_client::LearnerClient;
use gyro_sim::ACT_DIM;
use serde::Serialize;

use super::http::{connect, load_runtime, loopback_target, request, summarize, LatencySummary};

/// Arguments of `gyro-server bench act`.
#[derive(Args, Debug)]
pub struct ActBenchArgs {
    /// Base URL of the learner's HTTP API, or with --grpc its gRPC address (loopback only).
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    pub url: String,
    /// The run whose policy acts.
    #[arg(long)]
    pub run: String,
    /// Observation rows per request.
    #[arg(long, default_value_t = 1)]
    pub rows: usize,
    /// Concurrent connections, each with one request in flight.
    #[arg(long, default_value_t = 1)]
    pub connections: usize,
    /// Seconds of measurement (after a 1 s warm-up), at most 600.
    #[arg(long, default_value_t = 10.0)]
    pub seconds: f64,
    /// Which policy: live, best, latest, or "" (live while the run runs, else best).
    #[arg(long, default_value = "")]
    pub checkpoint: String,
    /// Call gRPC Act at --url instead of the REST endpoint.
    #[arg(long)]
    pub grpc: bool,
    /// Client worker threads (the server needs cores too).
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct ActBenchReport {
    url: String,
    transport: &'static str,
    run_id: String,
    rows: usize,
    connections: usize,
    client_threads: usize,
    seconds: f64,
    /// Which policy answered and its update count (from the first answer).
    checkpoint: String,
    updates: u64,
    rows_per_s: f64,
    #[serde(flatten)]
    latency: LatencySummary,
}

/// Observations that look like the simulator's (cos/sin pairs, scaled velocities, references),
/// different in every row; what the policy computes costs the same whatever they are.
fn observations(rows: usize) -> Vec<f32> {
    (0..rows)
        .flat_map(|r| {
            let a = r as f32 * 0.37;
            [
                a.cos(),
                a.sin(),
                (a * 1.3).sin() * 0.3,
                (a * 0.7).cos(),
                (a * 0.7).sin(),
                (a * 2.1).cos() * 0.2,
                (a * 0.5).sin(),
                (a * 0.9).cos() * 0.5,
                0.5,
            ]
        })
        .collect()
}

/// One connection's client.
enum Conn {
    Rest {
        addr: SocketAddr,
        sender: super::http::Sender,
        path: String,
        body: String,
    },
    Grpc {
        client: LearnerClient<tonic::transport::Channel>,
        request: pb::ActRequest,
    },
}

/// What one answer said: (checkpoint, updates, action values), or why it is an error.
type Answer = Result<(String, u64, usize), String>;

impl Conn {
    async fn open(args: &ActBenchArgs, addr: SocketAddr) -> anyhow::Result<Conn> {
        let obs = observations(args.rows);
        if args.grpc {
            let channel = tonic::transport::Endpoint::from_shared(args.url.clone())?
                .tcp_nodelay(true)
                .connect()
                .await
                .with_context(|| format!("cannot connect to {}", args.url))?;
            return Ok(Conn::Grpc {
                client: LearnerClient::new(channel),
                request: pb::ActRequest {
                    run_id: args.run.clone(),
                    observations: obs,
                    explore: false,
                    checkpoint: args.checkpoint.clone(),
                },
            });
        }
        let body = serde_json::json!({"observations": obs, "checkpoint": args.checkpoint});
        Ok(Conn::Rest {
            addr,
            sender: connect(addr).await?,
            path: format!("/api/runs/{}/act", args.run),
            body: body.to_string(),
        })
    }

    async fn act(&mut self) -> anyhow::Result<Answer> {
        match self {
            Conn::Rest {
                addr,
                sender,
                path,
                body,
            } => {
                let reply = request(sender, *addr, "POST", path, Some((body, ""))).await;
                let (status, bytes) = match reply {
                    Ok(r) => r,
                    Err(e) => {
                        // The connection is gone: open another one.
                        *sender = connect(*addr).await?;
                        return Ok(Err(format!("no answer: {e}")));
                    }
                };
                if !(200..300).contains(&status) {
                    return Ok(Err(format!(
                        "{status}: {}",
                        String::from_utf8_lossy(&bytes)
                    )));
                }
                let v: serde_json::Value =
                    serde_json::from_slice(&bytes).context("the answer is not JSON")?;
                Ok(Ok((
                    v["checkpoint"].as_str().unwrap_or_default().to_string(),
                    v["policy_version"].as_u64().unwrap_or(0),
                    v["actions"].as_array().map_or(0, Vec::len),
                )))
            }
            Conn::Grpc { client, request } => match client.act(request.clone()).await {
                Ok(r) => {
                    let r = r.into_inner();
                    Ok(Ok((r.checkpoint, r.policy_version, r.actions.len())))
                }
                Err(s) => Ok(Err(format!("{:?}: {}", s.code(), s.message()))),
            },
        }
    }
}

struct ConnResult {
    latencies: Vec<u64>,
    errors: u64,
    first: Option<Answer>,
}

async fn drive(
    args: Arc<ActBenchArgs>,
    addr: SocketAddr,
    warm_until: Instant,
    end: Instant,
) -> anyhow::Result<ConnResult> {
    let mut conn = Conn::open(&args, addr).await?;
    let expected = args.rows * ACT_DIM;
    let mut out = ConnResult {
        latencies: Vec::new(),
        errors: 0,
        first: None,
    };
    while Instant::now() < end {
        let t = Instant::now();
        let answer = conn.act().await?;
        let ns = t.elapsed().as_nanos() as u64;
        let ok = matches!(&answer, Ok((_, _, n)) if *n == expected);
        if out.first.is_none() {
            out.first = Some(match &answer {
                Ok((_, _, n)) if *n != expected => {
                    Err(format!("{n} action values for {} rows", args.rows))
                }
                other => other.clone(),
            });
        }
        if t >= warm_until {
            out.latencies.push(ns);
            out.errors += u64::from(!ok);
        }
    }
    Ok(out)
}

/// `gyro-server bench act`.
pub fn run(args: ActBenchArgs) -> anyhow::Result<()> {
    ensure!(
        (1..=16_384).contains(&args.rows),
        "--rows must be in 1..=16384 (the server's limit per call), got {}",
        args.rows
    );
    let runtime = load_runtime(args.seconds, args.connections, args.threads)?;
    let addr = loopback_target(&args.url)?;
    let args = Arc::new(args);
    runtime.block_on(async move {
        // One request first: a refusal (unknown run, no checkpoint) ends the bench at once.
        let mut probe = Conn::open(&args, addr).await?;
        let (checkpoint, updates, _) = probe
            .act()
            .await?
            .map_err(|e| anyhow::anyhow!("Act on {} was refused: {e}", args.run))?;
        drop(probe);
        let warm_until = Instant::now() + Duration::from_secs(1);
        let end = warm_until + Duration::from_secs_f64(args.seconds);
        let tasks: Vec<_> = (0..args.connections)
            .map(|_| tokio::spawn(drive(args.clone(), addr, warm_until, end)))
            .collect();
        let (mut latencies, mut errors, mut first_error) = (Vec::new(), 0, None);
        for t in tasks {
            let r = t.await.context("a connection task failed")??;
            latencies.extend(r.latencies);
            errors += r.errors;
            if let Some(Err(e)) = r.first {
                first_error.get_or_insert(e);
            }
        }
        let measured = (Instant::now().min(end) - warm_until)
            .as_secs_f64()
            .max(1e-9);
        let latency = summarize(latencies, errors, measured);
        let report = ActBenchReport {
            url: args.url.clone(),
            transport: if args.grpc { "grpc" } else { "rest" },
            run_id: args.run.clone(),
            rows: args.rows,
            connections: args.connections,
            client_threads: args.threads,
            seconds: measured,
            checkpoint,
            updates,
            rows_per_s: latency.requests_per_s * args.rows as f64,
            latency,
        };
        if args.json {
            println!("{}", serde_json::to_string_pretty(&report)?);
        } else {
            println!(
                "Act over {} · run {} ({} policy, {} updates) · {} rows/request · {} connections · {:.1} s",
                report.transport,
                report.run_id,
                report.checkpoint,
                report.updates,
                report.rows,
                report.connections,
                report.seconds
            );
            let l = &report.latency;
            println!(
                "| requests | errors | req/s | rows/s | p50 ms | p90 ms | p99 ms | max ms |\n|---:|---:|---:|---:|---:|---:|---:|---:|"
            );
            println!(
                "| {} | {} | {:.0} | {:.0} | {:.3} | {:.3} | {:.3} | {:.3} |",
                l.requests,
                l.errors,
                l.requests_per_s,
                report.rows_per_s,
                l.p50_ms,
                l.p90_ms,
                l.p99_ms,
                l.max_ms
            );
        }
        if let Some(e) = first_error {
            bail!("{errors} requests failed; the first: {e}");
        }
        ensure!(errors == 0, "{errors} requests failed");
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use gyro_sim::OBS_DIM;

    #[test]
    fn benchmark_observations_are_finite_rows_of_nine() {
        let o = observations(256);
        assert_eq!(o.len(), 256 * OBS_DIM);
        assert!(o.iter().all(|v| v.is_finite() && v.abs() <= 1.0));
        assert_ne!(o[..OBS_DIM], o[OBS_DIM..2 * OBS_DIM]);
    }
}
