//! `gyro-server health`: a health probe for container health checks (the images have no shell,
//! curl or grpc_health_probe, so the server binary probes itself).
//!
//! `--grpc URL` asks `grpc.health.v1.Health/Check` (service `--service`, default `""`: the
//! server as a whole) and needs `SERVING`; `--http URL` sends `GET /healthz` (or the URL's own
//! path) and needs status 200. With both, both must pass. Exit status 0: healthy; 1: not (the
//! reason is printed on stderr).

use std::io::{Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use clap::Args;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

/// Arguments of `gyro-server health`.
#[derive(Args, Debug)]
pub struct HealthArgs {
    /// gRPC server to ask (grpc.health.v1.Health/Check must answer SERVING), e.g.
    /// http://127.0.0.1:50051.
    #[arg(long, value_name = "URL", required_unless_present = "http")]
    pub grpc: Option<String>,
    /// Service name for the gRPC check ("": the server as a whole).
    #[arg(long, default_value = "")]
    pub service: String,
    /// HTTP server to ask (GET /healthz, or the URL's path, must answer 200), e.g.
    /// http://127.0.0.1:8080.
    #[arg(long, value_name = "URL")]
    pub http: Option<String>,
    /// Seconds before a check gives up.
    #[arg(long, default_value_t = 3.0)]
    pub timeout: f64,
}

/// Runs the checks; exit status 0 when all pass, 1 otherwise.
pub fn run(args: HealthArgs) -> ExitCode {
    let timeout = Duration::try_from_secs_f64(args.timeout)
        .ok()
        .filter(|d| !d.is_zero())
        .unwrap_or(Duration::from_secs(3));
    let mut ok = true;
    if let Some(url) = &args.grpc {
        match check_grpc(url, &args.service, timeout) {
            Ok(()) => println!("grpc {url}: SERVING"),
            Err(e) => {
                eprintln!("grpc {url}: unhealthy: {e:#}");
                ok = false;
            }
        }
    }
    if let Some(url) = &args.http {
        match check_http(url, timeout) {
            Ok(path) => println!("http {url}{path}: 200"),
            Err(e) => {
                eprintln!("http {url}: unhealthy: {e:#}");
                ok = false;
            }
        }
    }
    if ok {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    }
}

fn check_grpc(url: &str, service: &str, timeout: Duration) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(async {
        let endpoint = tonic::transport::Endpoint::from_shared(url.to_string())
            .with_context(|| format!("not a URL: {url}"))?
            .connect_timeout(timeout)
            .timeout(timeout);
        let channel = tokio::time::timeout(timeout, endpoint.connect())
            .await
            .context("connect timed out")?
            .context("cannot connect")?;
        let reply = HealthClient::new(channel)
            .check(HealthCheckRequest {
                service: service.to_string(),
            })
            .await
            .map_err(|s| anyhow::anyhow!("{:?}: {}", s.code(), s.message()))?
            .into_inner();
        match ServingStatus::try_from(reply.status) {
            Ok(ServingStatus::Serving) => Ok(()),
            Ok(s) => bail!("status {}", s.as_str_name()),
            Err(_) => bail!("status {}", reply.status),
        }
    })
}

/// `GET` over plain HTTP/1.1; returns the path asked.
fn check_http(url: &str, timeout: Duration) -> anyhow::Result<String> {
    let rest = url
        .strip_prefix("http://")
        .with_context(|| format!("only http:// URLs are supported: {url}"))?;
    let (authority, path) = match rest.find('/') {
        Some(i) if i + 1 < rest.len() => (&rest[..i], rest[i..].to_string()),
        Some(i) => (&rest[..i], "/healthz".to_string()),
        None => (rest, "/healthz".to_string()),
    };
    let has_port = authority
        .rsplit_once(':')
        .is_some_and(|(_, p)| p.parse::<u16>().is_ok());
    let hostport = if has_port {
        authority.to_string()
    } else {
        format!("{authority}:80")
    };
    let deadline = Instant::now() + timeout;
    let addrs: Vec<_> = hostport
        .to_socket_addrs()
        .with_context(|| format!("cannot resolve {hostport}"))?
        .collect();
    let mut last = None;
    let mut stream = None;
    for a in addrs {
        match TcpStream::connect_timeout(&a, timeout) {
            Ok(s) => {
                stream = Some(s);
                break;
            }
            Err(e) => last = Some(e),
        }
    }
    let mut stream = match (stream, last) {
        (Some(s), _) => s,
        (None, Some(e)) => return Err(e).with_context(|| format!("cannot connect to {hostport}")),
        (None, None) => bail!("{hostport} resolves to no address"),
    };
    let left = deadline
        .saturating_duration_since(Instant::now())
        .max(Duration::from_millis(100));
    stream.set_read_timeout(Some(left))?;
    stream.set_write_timeout(Some(left))?;
    write!(
        stream,
        "GET {path} HTTP/1.1\r\nHost: {authority}\r\nConnection: close\r\n\r\n"
    )?;
    let mut head = [0u8; 64];
    let mut n = 0;
    while n < 12 {
        let k = stream.read(&mut head[n..]).context("no answer")?;
        if k == 0 {
            break;
        }
        n += k;
    }
    let line = String::from_utf8_lossy(&head[..n]);
    let status = line
        .strip_prefix("HTTP/1.")
        .and_then(|s| s.get(2..5))
        .with_context(|| format!("not an HTTP answer: {line:?}"))?;
    if status != "200" {
        bail!("GET {path}: status {status}");
    }
    Ok(path)
}
