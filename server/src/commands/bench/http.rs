//! `bench http`: a bounded load test of the learner's HTTP API on loopback.
//!
//! `--connections` keep-alive HTTP/1.1 connections each send one request at a time (closed loop)
//! for `--seconds` after a short warm-up, cycling through the endpoints `GET /api/runs`,
//! `GET /api/runs/{id}`, `GET /metrics` and `GET /healthz`; every response body is read to its
//! end. Reported per endpoint and over all: requests, non-2xx answers, requests per second and
//! latency percentiles (p50, p90, p99, max; nearest rank).
//!
//! Only loopback targets are accepted: a load test must never leave this machine. `{id}` is the
//! first running run (or the newest run); `--start-run` starts a small BC run first so one is
//! active while measuring, and stops it afterwards.

use std::net::{IpAddr, SocketAddr, ToSocketAddrs};
use std::time::{Duration, Instant};

use anyhow::{bail, ensure, Context};
use clap::Args;
use http_body_util::{BodyExt, Full};
use hyper::body::Bytes;
use hyper_util::rt::TokioIo;
use serde::Serialize;

/// Arguments of `gyro-server bench http`.
#[derive(Args, Debug)]
pub struct HttpBenchArgs {
    /// Base URL of the learner's HTTP API (loopback only), e.g. http://127.0.0.1:8080.
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    pub url: String,
    /// Concurrent keep-alive connections, each with one request in flight.
    #[arg(long, default_value_t = 8)]
    pub connections: usize,
    /// Seconds of measurement (after a 1 s warm-up), at most 600.
    #[arg(long, default_value_t = 10.0)]
    pub seconds: f64,
    /// Stop after this many measured requests in all (a second bound beside --seconds).
    #[arg(long, default_value_t = 10_000_000)]
    pub max_requests: u64,
    /// Client worker threads (the server needs cores too).
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Start a small BC run first (so that one run is active) and stop it at the end.
    #[arg(long)]
    pub start_run: bool,
    /// Bearer token for --start-run on a server that has one.
    #[arg(long, env = "GYRO_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize, Debug, Clone, PartialEq)]
pub struct LatencySummary {
    pub requests: u64,
    pub errors: u64,
    pub requests_per_s: f64,
    pub p50_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
}

#[derive(Serialize)]
struct HttpBenchReport {
    url: String,
    connections: usize,
    client_threads: usize,
    seconds: f64,
    run_id: String,
    run_status: String,
    total: LatencySummary,
    endpoints: Vec<EndpointSummary>,
}

#[derive(Serialize)]
struct EndpointSummary {
    endpoint: String,
    #[serde(flatten)]
    summary: LatencySummary,
}

/// The nearest-rank `q` quantile (0 < q ≤ 1) of sorted values.
fn quantile(sorted: &[u64], q: f64) -> u64 {
    if sorted.is_empty() {
        return 0;
    }
    let rank = (q * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

/// Summarizes latencies in nanoseconds measured over `seconds`.
pub fn summarize(mut ns: Vec<u64>, errors: u64, seconds: f64) -> LatencySummary {
    ns.sort_unstable();
    let ms = |v: u64| v as f64 / 1e6;
    LatencySummary {
        requests: ns.len() as u64,
        errors,
        requests_per_s: ns.len() as f64 / seconds,
        p50_ms: ms(quantile(&ns, 0.50)),
        p90_ms: ms(quantile(&ns, 0.90)),
        p99_ms: ms(quantile(&ns, 0.99)),
        max_ms: ms(ns.last().copied().unwrap_or(0)),
    }
}

/// `http://HOST:PORT[/]` → a loopback socket address; anything else is an error.
pub(super) fn loopback_target(url: &str) -> anyhow::Result<SocketAddr> {
    let rest = url
        .strip_prefix("http://")
        .with_context(|| format!("--url must start with http:// (got {url})"))?;
    let authority = rest.trim_end_matches('/');
    ensure!(
        !authority.contains('/'),
        "--url is the server's base URL, without a path (got {url})"
    );
    let with_port = if authority
        .rsplit_once(':')
        .is_some_and(|(_, p)| !p.contains(']'))
    {
        authority.to_string()
    } else {
        format!("{authority}:80")
    };
    let addrs: Vec<SocketAddr> = with_port
        .to_socket_addrs()
        .with_context(|| format!("cannot resolve {authority}"))?
        .collect();
    let addr = addrs
        .iter()
        .copied()
        .find(|a| a.ip().is_loopback())
        .with_context(|| {
            format!(
                "{authority} is not a loopback address: this load test only targets this machine"
            )
        })?;
    debug_assert!(matches!(addr.ip(), IpAddr::V4(_) | IpAddr::V6(_)));
    Ok(addr)
}

pub(super) type Sender = hyper::client::conn::http1::SendRequest<Full<Bytes>>;

pub(super) async fn connect(addr: SocketAddr) -> anyhow::Result<Sender> {
    let stream = tokio::net::TcpStream::connect(addr)
        .await
        .with_context(|| format!("cannot connect to {addr}"))?;
    stream.set_nodelay(true)?;
    let (sender, conn) = hyper::client::conn::http1::handshake(TokioIo::new(stream)).await?;
    tokio::spawn(async move {
        let _ = conn.await;
    });
    Ok(sender)
}

/// One request; returns the status and the body.
pub(super) async fn request(
    sender: &mut Sender,
    addr: SocketAddr,
    method: &str,
    path: &str,
    body: Option<(&str, &str)>,
) -> anyhow::Result<(u16, Bytes)> {
    sender.ready().await?;
    let mut builder = hyper::Request::builder()
        .method(method)
        .uri(path)
        .header(hyper::header::HOST, addr.to_string());
    let payload = match body {
        Some((json, token)) => {
            builder = builder.header(hyper::header::CONTENT_TYPE, "application/json");
            if !token.is_empty() {
                builder = builder.header(hyper::header::AUTHORIZATION, format!("Bearer {token}"));
            }
            Bytes::from(json.to_string())
        }
        None => Bytes::new(),
    };
    let response = sender
        .send_request(builder.body(Full::new(payload))?)
        .await?;
    let status = response.status().as_u16();
    let bytes = response.into_body().collect().await?.to_bytes();
    Ok((status, bytes))
}

/// The run to fetch by id: started here (`start`), or the first running, or the newest.
async fn pick_run(
    addr: SocketAddr,
    start: bool,
    token: &str,
) -> anyhow::Result<(String, String, bool)> {
    let mut s = connect(addr).await?;
    if start {
        let spec = r#"{"algo":"bc","dataset":"fl-noisy","offline_steps":10000000,
            "settings":{"hidden":"64x2","batch_size":64,"dataset_episodes":50,"log_every":50,
            "eval_every":100000,"eval_trials":5,"final_eval_trials":5}}"#;
        let (status, body) =
            request(&mut s, addr, "POST", "/api/runs", Some((spec, token))).await?;
        ensure!(
            status == 201,
            "starting the run failed: {status} {}",
            String::from_utf8_lossy(&body)
        );
        let run: serde_json::Value = serde_json::from_slice(&body)?;
        let id = run["id"]
            .as_str()
            .context("the new run has an id")?
            .to_string();
        // Wait until it trains, so that the measurement sees an active run.
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            let (_, body) = request(&mut s, addr, "GET", &format!("/api/runs/{id}"), None).await?;
            let run: serde_json::Value = serde_json::from_slice(&body)?;
            let status = run["status"].as_str().unwrap_or("").to_string();
            if status == "running" || Instant::now() > deadline {
                return Ok((id, status, true));
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }
    let (status, body) = request(&mut s, addr, "GET", "/api/runs", None).await?;
    ensure!(status == 200, "GET /api/runs answered {status}");
    let list: serde_json::Value =
        serde_json::from_slice(&body).context("GET /api/runs is not JSON")?;
    let runs = list["runs"]
        .as_array()
        .context("GET /api/runs has no runs list")?;
    let run = runs
        .iter()
        .find(|r| r["status"] == "running")
        .or_else(|| runs.first())
        .context("the server has no runs: start one (gyroctl runs start …) or pass --start-run")?;
    Ok((
        run["id"].as_str().unwrap_or_default().to_string(),
        run["status"].as_str().unwrap_or_default().to_string(),
        false,
    ))
}

struct ConnResult {
    /// Per endpoint: latencies [ns] and non-2xx answers.
    latencies: Vec<Vec<u64>>,
    errors: Vec<u64>,
}

async fn drive(
    addr: SocketAddr,
    paths: std::sync::Arc<Vec<String>>,
    offset: usize,
    warm_until: Instant,
    end: Instant,
    budget: std::sync::Arc<std::sync::atomic::AtomicU64>,
) -> anyhow::Result<ConnResult> {
    use std::sync::atomic::Ordering;
    let mut sender = connect(addr).await?;
    let mut out = ConnResult {
        latencies: vec![Vec::new(); paths.len()],
        errors: vec![0; paths.len()],
    };
    let mut i = offset;
    loop {
        let now = Instant::now();
        if now >= end {
            break;
        }
        let measured = now >= warm_until;
        if measured
            && budget
                .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |b| b.checked_sub(1))
                .is_err()
        {
            break;
        }
        let k = i % paths.len();
        i += 1;
        let t = Instant::now();
        let result = request(&mut sender, addr, "GET", &paths[k], None).await;
        let ns = t.elapsed().as_nanos() as u64;
        let ok = matches!(result, Ok((s, _)) if (200..300).contains(&s));
        if result.is_err() {
            // The connection is gone (the server closed it): open another one.
            sender = connect(addr).await?;
        }
        if measured {
            out.latencies[k].push(ns);
            if !ok {
                out.errors[k] += 1;
            }
        }
    }
    Ok(out)
}

/// Checks the load every bench shares (duration, connections, client threads) and builds the
/// client's runtime.
pub fn load_runtime(
    seconds: f64,
    connections: usize,
    threads: usize,
) -> anyhow::Result<tokio::runtime::Runtime> {
    if !(seconds.is_finite() && seconds > 0.0 && seconds <= 600.0) {
        bail!("--seconds must be in (0, 600], got {seconds}");
    }
    ensure!(
        (1..=1024).contains(&connections),
        "--connections must be in 1..=1024, got {connections}"
    );
    ensure!(
        (1..=64).contains(&threads),
        "--threads must be in 1..=64, got {threads}"
    );
    Ok(tokio::runtime::Builder::new_multi_thread()
        .worker_threads(threads)
        .enable_all()
        .build()?)
}

/// `gyro-server bench http`.
pub fn run(args: HttpBenchArgs) -> anyhow::Result<()> {
    let runtime = load_runtime(args.seconds, args.connections, args.threads)?;
    let addr = loopback_target(&args.url)?;
    let token = args.token.clone().unwrap_or_default();
    runtime.block_on(async move {
        let (run_id, run_status, started) = pick_run(addr, args.start_run, &token).await?;
        let names = [
            "GET /api/runs",
            "GET /api/runs/{id}",
            "GET /metrics",
            "GET /healthz",
        ];
        let paths = std::sync::Arc::new(vec![
            "/api/runs".to_string(),
            format!("/api/runs/{run_id}"),
            "/metrics".to_string(),
            "/healthz".to_string(),
        ]);
        let warm_until = Instant::now() + Duration::from_secs(1);
        let end = warm_until + Duration::from_secs_f64(args.seconds);
        let budget = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(args.max_requests));
        let tasks: Vec<_> = (0..args.connections)
            .map(|c| {
                tokio::spawn(drive(
                    addr,
                    paths.clone(),
                    c,
                    warm_until,
                    end,
                    budget.clone(),
                ))
            })
            .collect();
        let mut per = vec![Vec::new(); paths.len()];
        let mut errors = vec![0u64; paths.len()];
        for t in tasks {
            let r = t.await.context("a connection task failed")??;
            for k in 0..paths.len() {
                per[k].extend(&r.latencies[k]);
                errors[k] += r.errors[k];
            }
        }
        let measured = (Instant::now().min(end) - warm_until)
            .as_secs_f64()
            .max(1e-9);
        if started {
            let mut s = connect(addr).await?;
            let _ = request(
                &mut s,
                addr,
                "POST",
                &format!("/api/runs/{run_id}/stop"),
                Some(("", &token)),
            )
            .await;
        }
        let total = summarize(per.concat(), errors.iter().sum(), measured);
        let endpoints: Vec<EndpointSummary> = names
            .iter()
            .zip(per)
            .zip(&errors)
            .map(|((n, ns), &e)| EndpointSummary {
                endpoint: n.to_string(),
                summary: summarize(ns, e, measured),
            })
            .collect();
        let report = HttpBenchReport {
            url: args.url.clone(),
            connections: args.connections,
            client_threads: args.threads,
            seconds: measured,
            run_id,
            run_status,
            total,
            endpoints,
        };
        if args.json {
            println!("{}", serde_json::to_string_pretty(&report)?);
        } else {
            println!(
                "{} connections, {} client thread(s), {:.1} s measured; run {} ({})",
                report.connections,
                report.client_threads,
                report.seconds,
                report.run_id,
                report.run_status
            );
            println!(
                "{:<22} {:>9} {:>7} {:>10} {:>8} {:>8} {:>8} {:>8}",
                "endpoint", "requests", "errors", "req/s", "p50 ms", "p90 ms", "p99 ms", "max ms"
            );
            let rows = report
                .endpoints
                .iter()
                .map(|e| (e.endpoint.as_str(), &e.summary))
                .chain([("all", &report.total)]);
            for (n, s) in rows {
                println!(
                    "{:<22} {:>9} {:>7} {:>10.0} {:>8.3} {:>8.3} {:>8.3} {:>8.3}",
                    n,
                    s.requests,
                    s.errors,
                    s.requests_per_s,
                    s.p50_ms,
                    s.p90_ms,
                    s.p99_ms,
                    s.max_ms
                );
            }
        }
        ensure!(
            report.total.errors == 0,
            "{} requests were answered with an error status",
            report.total.errors
        );
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_percentiles() {
        let s = summarize((1..=100).map(|v| v * 1_000_000).collect(), 0, 2.0);
        assert_eq!(
            (s.p50_ms, s.p90_ms, s.p99_ms, s.max_ms),
            (50.0, 90.0, 99.0, 100.0)
        );
        assert_eq!(s.requests_per_s, 50.0);
        let one = summarize(vec![7_000_000], 1, 1.0);
        assert_eq!((one.p50_ms, one.p99_ms, one.errors), (7.0, 7.0, 1));
        assert_eq!(summarize(vec![], 0, 1.0).max_ms, 0.0);
    }

    #[test]
    fn only_loopback_targets() {
        assert_eq!(
            loopback_target("http://127.0.0.1:8080/").unwrap(),
            "127.0.0.1:8080".parse().unwrap()
        );
        assert!(loopback_target("http://localhost:9")
            .unwrap()
            .ip()
            .is_loopback());
        assert!(loopback_target("http://[::1]:9")
            .unwrap()
            .ip()
            .is_loopback());
        for bad in [
            "http://10.0.0.1:80",
            "http://192.168.1.2:8080",
            "https://127.0.0.1:1",
            "127.0.0.1:8080",
            "http://127.0.0.1:8080/api",
        ] {
            assert!(loopback_target(bad).is_err(), "{bad}");
        }
    }
}
