//! `gyroctl actor`: a remote actor. It holds no weights: it steps a batch of environments on a
//! simulator server and asks the learner for actions (`Act`, central inference with the run's
//! current policy), and streams the transitions it collects into the run's replay
//! (`PushTransitions`; the run must have the setting `actors=remote`).
//!
//! Loop: create a batch on the sim server (unary CreateBatch, `--seed`, `--env-config`) → reset →
//! repeat `--steps` times { Act(observations) → Step(actions) → transitions of the instances
//! whose step was real (the autoreset contract: a `first = 1` reply means the action was ignored,
//! so no transition) → sent on the push stream every `--push-every` steps } → close the stream,
//! read the learner's counts, close the batch.
//!
//! The actor stops early, without error, when the run ends (Act answers FAILED_PRECONDITION):
//! a run with `actors=remote` finishes once it has received its budget. The summary (text, or one
//! JSON object with `--json`) says how many steps and transitions were sent, how many the learner
//! accepted and rejected, the policy versions seen, and the mean return of finished episodes.

use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use clap::Args;
use gyro_proto::learner::v1 as pb;
use gyro_proto::sim::v1 as sim;
use gyro_proto::sim::v1::simulator_client::SimulatorClient;
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::json;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Endpoint;
use tonic::Code;

use crate::{status_name, Client, Failure};

const OBS_DIM: usize = 9;
const ACT_DIM: usize = 2;

#[derive(Args, Debug)]
pub struct ActorArgs {
    /// The run to act for and feed (it must be running; with actors=remote to take transitions).
    #[arg(long)]
    pub run: String,
    /// Environment instances in the actor's batch on the sim server.
    #[arg(long, default_value_t = 16)]
    pub envs: u32,
    /// Batched environment steps to take (each gives up to `--envs` transitions).
    #[arg(long, default_value_t = 1000)]
    pub steps: u64,
    /// Act with the policy's exploration noise (collecting experience); without it, the
    /// deterministic policy.
    #[arg(long)]
    pub explore: bool,
    /// Seed of the actor's batch (its instances' episodes).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Environment configuration as gyro_sim::EnvConfig JSON (empty: the defaults); use the
    /// run's, so its transitions come from the environment it evaluates on.
    #[arg(long, default_value = "")]
    pub env_config: String,
    /// Batched steps per pushed batch of transitions.
    #[arg(long, default_value_t = 1)]
    pub push_every: u64,
    /// Seconds to wait for a queued run to start running.
    #[arg(long, default_value_t = 60.0)]
    pub wait: f64,
}

/// Transitions collected since the last push, in the wire's columns.
#[derive(Default)]
struct Pending {
    batch: pb::TransitionBatch,
}

impl Pending {
    fn len(&self) -> usize {
        self.batch.rewards.len()
    }

    /// Adds the real transitions of one step (instances whose reply is not a new episode's first).
    fn add(&mut self, obs: &[f32], actions: &[f32], out: &sim::StepResponse) -> usize {
        let mut added = 0;
        for i in 0..out.rewards.len() {
            if out.first.get(i).copied().unwrap_or(0) != 0 {
                continue;
            }
            let o = i * OBS_DIM..(i + 1) * OBS_DIM;
            let b = &mut self.batch;
            b.observations.extend_from_slice(&obs[o.clone()]);
            b.actions
                .extend_from_slice(&actions[i * ACT_DIM..(i + 1) * ACT_DIM]);
            b.rewards.push(out.rewards[i]);
            b.next_observations.extend_from_slice(&out.observations[o]);
            b.terminals.push(u8::from(out.terminated[i] != 0));
            b.truncations.push(u8::from(out.truncated[i] != 0));
            added += 1;
        }
        added
    }

    fn take(&mut self, run: &str) -> pb::TransitionBatch {
        let mut b = std::mem::take(&mut self.batch);
        b.run_id = run.to_string();
        b
    }
}

/// Waits until the run is RUNNING (up to `wait`); errors when it ended or never started.
async fn wait_running(client: &mut Client, run: &str, wait: Duration) -> Result<(), Failure> {
    let deadline = Instant::now() + wait;
    loop {
        let req = client.request(pb::GetRunRequest {
            id: run.to_string(),
        });
        let r = client.inner.get_run(req).await?.into_inner();
        match status_name(r.status) {
            "running" => return Ok(()),
            "queued" if Instant::now() < deadline => {
                tokio::time::sleep(Duration::from_millis(200)).await
            }
            other => {
                return Err(Failure::RunEnded(format!(
                    "run {run} is {other}; an actor needs a running run"
                )))
            }
        }
    }
}

fn check(args: &ActorArgs) -> anyhow::Result<()> {
    if !(1..=65_536).contains(&args.envs) {
        bail!("--envs must be in 1..=65536, got {}", args.envs);
    }
    if args.steps == 0 || args.push_every == 0 {
        bail!("--steps and --push-every must be ≥ 1");
    }
    if !(args.wait.is_finite() && args.wait >= 0.0) {
        bail!("--wait must be a non-negative number of seconds");
    }
    Ok(())
}

/// Runs the actor (see the module docs) and prints its summary.
pub async fn run(
    learner: &mut Client,
    sim_url: &str,
    args: &ActorArgs,
    json_out: bool,
) -> Result<(), Failure> {
    check(args)?;
    let channel = Endpoint::from_shared(sim_url.to_string())
        .with_context(|| format!("bad --sim URL `{sim_url}`"))?
        .connect_timeout(Duration::from_secs(5))
        .connect()
        .await
        .with_context(|| format!("cannot reach the simulator at {sim_url}"))?;
    let limit = 64 << 20;
    let mut simc = SimulatorClient::new(channel)
        .max_decoding_message_size(limit)
        .max_encoding_message_size(limit);
    wait_running(learner, &args.run, Duration::from_secs_f64(args.wait)).await?;
    let sim_err = |what: &str, s: tonic::Status| {
        Failure::Other(anyhow::anyhow!(
            "simulator {what}: {:?}: {}",
            s.code(),
            s.message()
        ))
    };
    let created = simc
        .create_batch(sim::CreateBatchRequest {
            count: args.envs,
            seed: args.seed,
            env_config_json: args.env_config.clone(),
        })
        .await
        .map_err(|s| sim_err("CreateBatch", s))?
        .into_inner();
    let batch_id = created.batch_id;
    let result = drive(learner, &mut simc, batch_id, args, json_out).await;
    // The batch is freed whatever happened (a failure here only leaves it to server shutdown).
    let _ = simc.close_batch(sim::CloseBatchRequest { batch_id }).await;
    let summary = result?;
    if json_out {
        println!("{summary}");
    } else {
        let s = &summary;
        println!(
            "actor on {}: {} steps × {} envs, {} transitions sent ({} accepted, {} rejected), \
             policy versions {}–{}, {} episodes (mean return {}), {:.0} env steps/s{}",
            args.run,
            s["steps"],
            args.envs,
            s["transitions_sent"],
            s["accepted"],
            s["rejected"],
            s["first_policy_version"],
            s["last_policy_version"],
            s["episodes"],
            s["mean_return"],
            s["env_steps_per_s"].as_f64().unwrap_or(0.0),
            if s["run_ended"] == true {
                "; the run ended"
            } else {
                ""
            }
        );
        if let Some(errors) = s["errors"].as_array().filter(|e| !e.is_empty()) {
            for e in errors {
                println!("  rejected: {}", e.as_str().unwrap_or_default());
            }
        }
    }
    Ok(())
}

/// The act–step–push loop on a created batch; returns the summary.
async fn drive(
    learner: &mut Client,
    simc: &mut SimulatorClient<tonic::transport::Channel>,
    batch_id: u64,
    args: &ActorArgs,
    json_out: bool,
) -> Result<serde_json::Value, Failure> {
    let n = args.envs as usize;
    let mut obs = simc
        .reset(sim::ResetRequest { batch_id })
        .await
        .map_err(|s| anyhow::anyhow!("simulator Reset: {:?}: {}", s.code(), s.message()))?
        .into_inner()
        .observations;
    if obs.len() != n * OBS_DIM {
        return Err(anyhow::anyhow!(
            "the simulator returned {} observation values for {n} instances",
            obs.len()
        )
        .into());
    }
    // The push stream: batches go into the channel, the call runs beside the loop.
    let (tx, rx) = mpsc::channel::<pb::TransitionBatch>(8);
    let mut push_client = learner.inner.clone();
    let push_req = learner.request(ReceiverStream::new(rx));
    let push = tokio::spawn(async move { push_client.push_transitions(push_req).await });

    let bar = if json_out {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(args.steps)
    };
    bar.set_style(
        ProgressStyle::with_template("actor [{bar:30}] {pos}/{len} steps ({eta}) {msg}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    let started = Instant::now();
    let mut pending = Pending::default();
    let (mut sent, mut steps, mut episodes) = (0u64, 0u64, 0u64);
    let mut returns = vec![0.0f64; n];
    let mut return_sum = 0.0;
    let (mut first_version, mut last_version) = (None, 0u64);
    let mut run_ended = false;
    let mut push_closed = false;
    while steps < args.steps {
        let req = learner.request(pb::ActRequest {
            run_id: args.run.clone(),
            observations: obs.clone(),
            explore: args.explore,
            // The run's current policy, and an end when the run ends: a finished run's
            // checkpoints would answer otherwise.
            checkpoint: "live".into(),
        });
        let acted = match learner.inner.act(req).await {
            Ok(r) => r.into_inner(),
            Err(s) if s.code() == Code::FailedPrecondition => {
                run_ended = true;
                break;
            }
            Err(s) => return Err(s.into()),
        };
        first_version.get_or_insert(acted.policy_version);
        last_version = acted.policy_version;
        if acted.actions.len() != n * ACT_DIM {
            return Err(anyhow::anyhow!(
                "the learner returned {} action values for {n} observations",
                acted.actions.len()
            )
            .into());
        }
        let out = simc
            .step(sim::StepRequest {
                batch_id,
                actions: acted.actions.clone(),
            })
            .await
            .map_err(|s| anyhow::anyhow!("simulator Step: {:?}: {}", s.code(), s.message()))?
            .into_inner();
        if out.observations.len() != n * OBS_DIM
            || out.rewards.len() != n
            || out.first.len() != n
            || out.terminated.len() != n
            || out.truncated.len() != n
        {
            return Err(anyhow::anyhow!("the simulator returned a malformed step").into());
        }
        pending.add(&obs, &acted.actions, &out);
        for (i, ret) in returns.iter_mut().enumerate() {
            if out.first[i] == 0 {
                *ret += out.rewards[i] as f64;
            }
            if out.truncated[i] != 0 || out.terminated[i] != 0 {
                episodes += 1;
                return_sum += *ret;
                *ret = 0.0;
            }
        }
        obs = out.observations;
        steps += 1;
        if steps.is_multiple_of(args.push_every) && pending.len() > 0 {
            let k = pending.len() as u64;
            if tx.send(pending.take(&args.run)).await.is_err() {
                // The call ended early (refused): its status says why, below.
                push_closed = true;
                break;
            }
            sent += k;
        }
        bar.set_position(steps);
        bar.set_message(format!("policy v{last_version}, {sent} transitions"));
    }
    if !push_closed && pending.len() > 0 && !run_ended {
        let k = pending.len() as u64;
        if tx.send(pending.take(&args.run)).await.is_ok() {
            sent += k;
        }
    }
    drop(tx);
    bar.finish_and_clear();
    let reply = push
        .await
        .map_err(|e| anyhow::anyhow!("the push task failed: {e}"))?;
    let reply = match reply {
        Ok(r) => r.into_inner(),
        // A run that ended while the stream opened: nothing more to say than that.
        Err(s) if s.code() == Code::FailedPrecondition && run_ended => {
            pb::PushTransitionsResponse::default()
        }
        Err(s) => return Err(s.into()),
    };
    let secs = started.elapsed().as_secs_f64();
    Ok(json!({
        "run": args.run,
        "steps": steps,
        "envs": n,
        "transitions_sent": sent,
        "accepted": reply.accepted,
        "rejected": reply.rejected,
        "errors": reply.errors,
        "first_policy_version": first_version.unwrap_or(0),
        "last_policy_version": last_version,
        "episodes": episodes,
        "mean_return": if episodes > 0 { json!(return_sum / episodes as f64) } else { json!(null) },
        "seconds": secs,
        "env_steps_per_s": (steps * n as u64) as f64 / secs.max(1e-9),
        "run_ended": run_ended,
    }))
}
