//! `gyroctl sim bench`: remote stepping throughput against a `gyro-server sim` over its pipelined
//! `Session` stream (the client keeps several step requests in flight).

use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use clap::Args;
use gyro_proto::sim::v1 as sim;
use gyro_proto::sim::v1::session_request::Request as Q;
use gyro_proto::sim::v1::session_response::Response as R;
use gyro_proto::sim::v1::simulator_client::SimulatorClient;
use serde_json::json;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Endpoint;

#[derive(Args, Debug)]
pub struct SimBenchArgs {
    /// Instances in the remote batch.
    #[arg(long, default_value_t = 4096)]
    pub batch: u32,
    /// Seconds of measurement.
    #[arg(long, default_value_t = 3.0)]
    pub seconds: f64,
    /// Step requests kept in flight.
    #[arg(long, default_value_t = 4)]
    pub pipeline: usize,
}

async fn next(responses: &mut tonic::Streaming<sim::SessionResponse>) -> anyhow::Result<R> {
    let msg = responses
        .message()
        .await
        .context("session stream failed")?
        .context("the server closed the session")?;
    match msg.response {
        Some(R::Error(e)) => bail!("server error {}: {}", e.code, e.message),
        Some(r) => Ok(r),
        None => bail!("empty session response"),
    }
}

/// Runs the benchmark and prints a line (or JSON with `env_steps_per_s`).
pub async fn run(url: &str, args: &SimBenchArgs, json_out: bool) -> anyhow::Result<()> {
    if !(args.seconds.is_finite() && args.seconds > 0.0 && args.seconds <= 3600.0) {
        bail!("--seconds must be in (0, 3600], got {}", args.seconds);
    }
    if args.batch == 0 || !(1..=64).contains(&args.pipeline) {
        bail!("--batch must be ≥ 1 and --pipeline in 1..=64");
    }
    let channel = Endpoint::from_shared(url.to_string())
        .with_context(|| format!("bad --sim URL `{url}`"))?
        .connect()
        .await
        .with_context(|| format!("cannot reach the simulator at {url}"))?;
    let limit = 64 << 20;
    let mut client = SimulatorClient::new(channel)
        .max_decoding_message_size(limit)
        .max_encoding_message_size(limit);
    let (tx, rx) = mpsc::channel(args.pipeline + 2);
    let mut responses = client.session(ReceiverStream::new(rx)).await?.into_inner();
    let send = |seq: u64, request: Q| {
        let tx = tx.clone();
        async move {
            tx.send(sim::SessionRequest {
                sequence: seq,
                request: Some(request),
            })
            .await
            .map_err(|_| anyhow::anyhow!("the session stream closed"))
        }
    };
    send(
        0,
        Q::Create(sim::CreateBatchRequest {
            count: args.batch,
            seed: 1,
            env_config_json: String::new(),
        }),
    )
    .await?;
    let R::Created(created) = next(&mut responses).await? else {
        bail!("unexpected reply to CreateBatch");
    };
    let id = created.batch_id;
    send(1, Q::Reset(sim::ResetRequest { batch_id: id })).await?;
    next(&mut responses).await?;
    let actions: Vec<f32> = (0..args.batch as usize * 2)
        .map(|i| ((i as f32) * 0.7548).sin())
        .collect();
    let step = |seq| {
        send(
            seq,
            Q::Step(sim::StepRequest {
                batch_id: id,
                actions: actions.clone(),
            }),
        )
    };
    let mut seq = 2;
    for _ in 0..args.pipeline {
        step(seq).await?;
        seq += 1;
    }
    // Warm-up, then measure.
    for _ in 0..8 {
        next(&mut responses).await?;
        step(seq).await?;
        seq += 1;
    }
    let start = Instant::now();
    let mut done = 0u64;
    while start.elapsed() < Duration::from_secs_f64(args.seconds) {
        let R::Step(r) = next(&mut responses).await? else {
            bail!("unexpected reply to Step");
        };
        if r.rewards.len() != args.batch as usize {
            bail!(
                "a step reply with {} rewards for {} instances",
                r.rewards.len(),
                args.batch
            );
        }
        done += 1;
        step(seq).await?;
        seq += 1;
    }
    let seconds = start.elapsed().as_secs_f64();
    let rate = done as f64 * args.batch as f64 / seconds;
    if json_out {
        println!(
            "{}",
            json!({"batch": args.batch, "pipeline": args.pipeline, "steps": done, "seconds": seconds, "env_steps_per_s": rate})
        );
    } else {
        println!(
            "remote stepping · batch {} · {} in flight: {:.3e} env steps/s ({done} batched steps in {seconds:.2} s)",
            args.batch, args.pipeline, rate
        );
    }
    Ok(())
}
