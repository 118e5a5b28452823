//! `gyro.learner.v1.Learner` over gRPC, on the [`Manager`]. The wire contract (fields, errors,
//! stream semantics) is documented in `proto/proto/gyro/learner/v1/learner.proto`; errors are
//! [`ApiError`]s, turned into statuses by their one mapping (`error.rs`).

use std::pin::Pin;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use gyro_learner::actors::ActorMode;
use gyro_learner::TransitionColumns;
use gyro_proto::learner::v1 as pb;
use gyro_proto::learner::v1::learner_server::Learner;
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

use super::actors::{check_batch, ActorStats, RunPort};
use super::auth::Token;
use super::error::ApiError;
use super::manager::Manager;
use super::spec::RunSpec;
use super::store::{Status as RunStatus, StoredEvent};
use super::sweeps::SweepView;
use super::views::RunView;
use super::watch::WatchItem;

/// How long StopRun waits for a running run to stop.
pub const STOP_WAIT: Duration = Duration::from_secs(10);
/// Rejection reasons a PushTransitionsResponse lists at most.
const MAX_PUSH_ERRORS: usize = 16;

#[derive(Clone)]
pub struct LearnerService {
    manager: Arc<Manager>,
    token: Token,
}

impl LearnerService {
    pub fn new(manager: Arc<Manager>, token: Token) -> LearnerService {
        LearnerService { manager, token }
    }

    fn count(&self) {
        self.manager
            .counters
            .grpc_requests
            .fetch_add(1, Ordering::Relaxed);
    }

    fn authorize<T>(&self, request: &Request<T>) -> Result<(), Status> {
        let header = request
            .metadata()
            .get("authorization")
            .map(|v| v.to_str().unwrap_or("\u{0}"));
        self.token.check(header).map_err(|e| self.rejected(e))
    }

    async fn blocking<T, F>(&self, f: F) -> Result<T, Status>
    where
        T: Send + 'static,
        F: FnOnce(&Manager) -> Result<T, ApiError> + Send + 'static,
    {
        self.manager.blocking(f).await.map_err(|e| self.rejected(e))
    }
}

/// The run spec of a StartRun request; a malformed `env_json` is an INVALID_ARGUMENT message.
pub(crate) fn spec_from_pb(s: pb::RunSpec) -> Result<RunSpec, String> {
    let env = match s.env_json.trim() {
        "" => None,
        json => Some(
            serde_json::from_str::<serde_json::Map<String, serde_json::Value>>(json)
                .map_err(|e| format!("env_json must be a JSON object: {e}"))?,
        ),
    };
    Ok(RunSpec {
        algo: s.algo,
        dataset: Some(s.dataset).filter(|d| !d.trim().is_empty()),
        offline_steps: s.offline_steps,
        online_steps: s.online_steps,
        seed: s.seed,
        settings: s.settings.into_iter().collect(),
        env,
    })
}

fn spec_to_pb(s: &RunSpec) -> pb::RunSpec {
    pb::RunSpec {
        algo: s.algo.clone(),
        dataset: s.dataset.clone().unwrap_or_default(),
        offline_steps: s.offline_steps,
        online_steps: s.online_steps,
        seed: s.seed,
        settings: s.settings.clone().into_iter().collect(),
        env_json: s
            .env
            .as_ref()
            .map(|e| serde_json::Value::Object(e.clone()).to_string())
            .unwrap_or_default(),
    }
}

fn status_to_pb(s: RunStatus) -> pb::RunStatus {
    match s {
        RunStatus::Queued => pb::RunStatus::Queued,
        RunStatus::Running => pb::RunStatus::Running,
        RunStatus::Finished => pb::RunStatus::Finished,
        RunStatus::Failed => pb::RunStatus::Failed,
        RunStatus::Stopped => pb::RunStatus::Stopped,
    }
}

pub fn run_to_pb(v: &RunView) -> pb::Run {
    let r = &v.row;
    pb::Run {
        id: r.id.clone(),
        spec: Some(spec_to_pb(&r.spec)),
        status: status_to_pb(r.status) as i32,
        created_unix_ms: r.created_unix_ms,
        updated_unix_ms: r.updated_unix_ms,
        error: r.error.clone().unwrap_or_default(),
        step: r.step,
        total_steps: r.total_steps,
        last_seq: r.last_seq,
        resumes: r.resumes,
        stop_requested: v.stop_requested,
        final_success_rate: r.final_success_rate,
        actors: v.actors.as_ref().map(|a| pb::ActorStatus {
            mode: a.mode.to_string(),
            act_requests: a.act_requests,
            act_rows: a.act_rows,
            transitions_accepted: a.transitions_accepted,
            transitions_rejected: a.transitions_rejected,
            open_streams: a.open_streams,
            last_push_unix_ms: a.last_push_unix_ms,
        }),
        sims: v
            .sims
            .iter()
            .flat_map(|s| &s.servers)
            .map(|s| pb::SimServer {
                url: s.url.clone(),
                state: serde_json::to_value(s.state)
                    .ok()
                    .and_then(|v| v.as_str().map(str::to_string))
                    .unwrap_or_default(),
                failures: s.failures,
                shards: s.shards.iter().map(|&j| j as u32).collect(),
            })
            .collect(),
        sims_waiting: v.sims.as_ref().is_some_and(|s| s.waiting),
        sweep_id: r.sweep.as_ref().map(|t| t.id.clone()).unwrap_or_default(),
        sweep_index: r.sweep.as_ref().map_or(0, |t| t.index),
        external: r.external,
        worker: r.worker.clone().unwrap_or_default(),
    }
}

pub fn sweep_to_pb(v: &SweepView) -> pb::Sweep {
    let c = &v.counts;
    pb::Sweep {
        id: v.id.clone(),
        name: v.name.clone(),
        status: v.status.to_string(),
        spec_json: v.spec.to_string(),
        execution: v.execution.as_str().to_string(),
        created_unix_ms: v.created_unix_ms,
        updated_unix_ms: v.updated_unix_ms,
        total_runs: v.total_runs,
        counts: Some(pb::SweepCounts {
            queued: c.queued,
            running: c.running,
            finished: c.finished,
            failed: c.failed,
            stopped: c.stopped,
        }),
        runs: v.runs.iter().flatten().map(run_to_pb).collect(),
        comparison_json: v
            .comparison
            .as_ref()
            .and_then(|c| serde_json::to_string(c).ok())
            .unwrap_or_default(),
        comparison_markdown: v
            .comparison
            .as_ref()
            .map(|c| c.markdown.clone())
            .unwrap_or_default(),
        stop_requested: v.stop_requested,
    }
}

fn columns_from_pb(b: pb::TransitionBatch) -> TransitionColumns {
    TransitionColumns {
        observations: b.observations,
        actions: b.actions,
        rewards: b.rewards,
        next_observations: b.next_observations,
        terminals: b.terminals,
        truncations: b.truncations,
    }
}

fn event_to_pb(e: StoredEvent) -> pb::MetricEvent {
    pb::MetricEvent {
        seq: e.seq,
        key: e.key,
        value: e.value.unwrap_or(f64::NAN),
        step: e.step,
        time: e.time,
    }
}

type WatchStream = Pin<Box<dyn Stream<Item = Result<pb::WatchRunResponse, Status>> + Send>>;

#[tonic::async_trait]
impl Learner for LearnerService {
    async fn start_run(
        &self,
        request: Request<pb::StartRunRequest>,
    ) -> Result<Response<pb::Run>, Status> {
        self.count();
        self.authorize(&request)?;
        let spec = request
            .into_inner()
            .spec
            .ok_or_else(|| Status::invalid_argument("StartRunRequest.spec is required"))?;
        let spec = spec_from_pb(spec).map_err(Status::invalid_argument)?;
        let run = self.blocking(move |m| m.start(&spec)).await?;
        Ok(Response::new(run_to_pb(&run)))
    }

    async fn stop_run(
        &self,
        request: Request<pb::StopRunRequest>,
    ) -> Result<Response<pb::Run>, Status> {
        self.count();
        self.authorize(&request)?;
        let id = request.into_inner().id;
        let run_id = id.clone();
        let run = self.blocking(move |m| m.stop(&run_id)).await?;
        let run = if run.row.status.is_terminal() {
            run
        } else {
            self.manager
                .wait_settled(&id, STOP_WAIT)
                .await
                .map_err(|e| self.rejected(e))?
        };
        Ok(Response::new(run_to_pb(&run)))
    }

    async fn get_run(
        &self,
        request: Request<pb::GetRunRequest>,
    ) -> Result<Response<pb::Run>, Status> {
        self.count();
        let id = request.into_inner().id;
        let run = self.blocking(move |m| m.get(&id)).await?;
        Ok(Response::new(run_to_pb(&run)))
    }

    async fn list_runs(
        &self,
        _request: Request<pb::ListRunsRequest>,
    ) -> Result<Response<pb::ListRunsResponse>, Status> {
        self.count();
        let runs = self.blocking(|m| m.list()).await?;
        Ok(Response::new(pb::ListRunsResponse {
            runs: runs.iter().map(run_to_pb).collect(),
        }))
    }

    type WatchRunStream = WatchStream;

    async fn watch_run(
        &self,
        request: Request<pb::WatchRunRequest>,
    ) -> Result<Response<Self::WatchRunStream>, Status> {
        self.count();
        let req = request.into_inner();
        let rx = self
            .manager
            .watch(&req.id, req.after_seq, req.keys, req.follow)
            .map_err(|e| self.rejected(e))?;
        let stream = ReceiverStream::new(rx).map(|item| {
            Ok(pb::WatchRunResponse {
                item: Some(match item {
                    WatchItem::Event(e) => pb::watch_run_response::Item::Event(event_to_pb(e)),
                    WatchItem::Run(v) => pb::watch_run_response::Item::Run(run_to_pb(&v)),
                }),
            })
        });
        Ok(Response::new(Box::pin(stream)))
    }

    async fn start_sweep(
        &self,
        request: Request<pb::StartSweepRequest>,
    ) -> Result<Response<pb::Sweep>, Status> {
        self.count();
        self.authorize(&request)?;
        let text = request.into_inner().spec_json;
        let sweep = self.blocking(move |m| m.start_sweep(&text)).await?;
        Ok(Response::new(sweep_to_pb(&sweep)))
    }

    async fn get_sweep(
        &self,
        request: Request<pb::GetSweepRequest>,
    ) -> Result<Response<pb::Sweep>, Status> {
        self.count();
        let id = request.into_inner().id;
        let sweep = self.blocking(move |m| m.sweep(&id, true)).await?;
        Ok(Response::new(sweep_to_pb(&sweep)))
    }

    async fn list_sweeps(
        &self,
        _request: Request<pb::ListSweepsRequest>,
    ) -> Result<Response<pb::ListSweepsResponse>, Status> {
        self.count();
        let sweeps = self.blocking(|m| m.sweeps()).await?;
        Ok(Response::new(pb::ListSweepsResponse {
            sweeps: sweeps.iter().map(sweep_to_pb).collect(),
        }))
    }

    async fn stop_sweep(
        &self,
        request: Request<pb::StopSweepRequest>,
    ) -> Result<Response<pb::Sweep>, Status> {
        self.count();
        self.authorize(&request)?;
        let id = request.into_inner().id;
        let sweep = self.blocking(move |m| m.stop_sweep(&id)).await?;
        Ok(Response::new(sweep_to_pb(&sweep)))
    }

    async fn claim_sweep_run(
        &self,
        request: Request<pb::ClaimSweepRunRequest>,
    ) -> Result<Response<pb::Run>, Status> {
        self.count();
        self.authorize(&request)?;
        let req = request.into_inner();
        let spec: RunSpec = serde_json::from_str(&req.spec_json).map_err(|e| {
            self.rejected(ApiError::Invalid(format!(
                "spec_json is not a run spec: {e}"
            )))
        })?;
        let run = self
            .blocking(move |m| {
                m.claim_sweep_run(
                    &req.sweep_id,
                    req.index,
                    &spec,
                    &req.worker,
                    req.resume_step,
                )
            })
            .await?;
        Ok(Response::new(run_to_pb(&run)))
    }

    async fn report_metrics(
        &self,
        request: Request<pb::ReportMetricsRequest>,
    ) -> Result<Response<pb::ReportMetricsResponse>, Status> {
        self.count();
        self.authorize(&request)?;
        let req = request.into_inner();
        let events: Vec<gyro_learner::train::MetricEvent> = req
            .events
            .into_iter()
            .map(|e| gyro_learner::train::MetricEvent {
                key: e.key,
                value: e.value,
                step: e.step,
                time: e.time,
            })
            .collect();
        let last_seq = self
            .blocking(move |m| m.report_metrics(&req.run_id, &events))
            .await?;
        Ok(Response::new(pb::ReportMetricsResponse { last_seq }))
    }

    async fn finish_sweep_run(
        &self,
        request: Request<pb::FinishSweepRunRequest>,
    ) -> Result<Response<pb::Run>, Status> {
        self.count();
        self.authorize(&request)?;
        let req = request.into_inner();
        let run = self
            .blocking(move |m| m.finish_sweep_run(&req.run_id, &req.report_json, &req.error))
            .await?;
        Ok(Response::new(run_to_pb(&run)))
    }

    async fn get_policy(
        &self,
        request: Request<pb::GetPolicyRequest>,
    ) -> Result<Response<pb::Policy>, Status> {
        self.count();
        let req = request.into_inner();
        let id = req.id.clone();
        let p = self
            .blocking(move |m| m.policy(&id, req.if_newer_than))
            .await?;
        Ok(Response::new(pb::Policy {
            run_id: req.id,
            algo: p.algo,
            algo_config_json: p.algo_config_json,
            version: p.version,
            files: p
                .files
                .into_iter()
                .map(|(name, content)| pb::PolicyFile { name, content })
                .collect(),
            unchanged: p.unchanged,
        }))
    }

    async fn act(
        &self,
        request: Request<pb::ActRequest>,
    ) -> Result<Response<pb::ActResponse>, Status> {
        self.count();
        let req = request.into_inner();
        let served = self
            .manager
            .act(&req.run_id, req.observations, req.explore, &req.checkpoint)
            .await
            .map_err(|e| self.rejected(e))?;
        Ok(Response::new(pb::ActResponse {
            run_id: req.run_id,
            actions: served.actions,
            policy_version: served.updates,
            checkpoint: served.checkpoint.to_string(),
            success_rate: served.success_rate,
        }))
    }

    async fn export_policy(
        &self,
        request: Request<pb::ExportPolicyRequest>,
    ) -> Result<Response<pb::ExportPolicyResponse>, Status> {
        self.count();
        let req = request.into_inner();
        let file = self
            .blocking(move |m| m.export_policy(&req.run_id, &req.checkpoint, &req.format))
            .await?;
        Ok(Response::new(pb::ExportPolicyResponse {
            model: file.bytes,
            format: file.format.to_string(),
            checkpoint: file.checkpoint.to_string(),
            updates: file.updates,
            algo: file.algo,
            metadata_json: file.metadata.to_string(),
            file_name: file.file_name,
        }))
    }

    async fn push_transitions(
        &self,
        request: Request<Streaming<pb::TransitionBatch>>,
    ) -> Result<Response<pb::PushTransitionsResponse>, Status> {
        self.count();
        self.authorize(&request)?;
        let mut stream = request.into_inner();
        let mut out = pb::PushTransitionsResponse::default();
        let mut run: Option<(String, RunPort, OpenStream)> = None;
        let mut index = 0u64;
        while let Some(batch) = stream.message().await? {
            let port = match &run {
                Some((id, port, _)) if batch.run_id.is_empty() || batch.run_id == *id => {
                    port.clone()
                }
                Some((id, _, _)) => {
                    return Err(self.rejected(ApiError::Invalid(format!(
                    "batch {index} names run `{}` but this stream feeds {id}; one run per stream",
                    batch.run_id
                ))))
                }
                None => {
                    let id = batch.run_id.clone();
                    if id.is_empty() {
                        return Err(self.rejected(ApiError::Invalid(
                            "the stream's first batch must name its run (run_id)".into(),
                        )));
                    }
                    let port = self.port(&id).await?;
                    if port.mode != ActorMode::Remote {
                        return Err(self.rejected(ApiError::Conflict(format!(
                            "run {id} steps its own environments and takes no transitions (start \
                             it with the setting actors=remote)"
                        ))));
                    }
                    let open = OpenStream::new(port.stats.clone());
                    run = Some((id, port.clone(), open));
                    port
                }
            };
            let n = batch.rewards.len() as u64;
            let taken = match check_batch(columns_from_pb(batch)) {
                Ok(columns) => port
                    .push(columns)
                    .await
                    .map_err(|e| e.message().to_string()),
                Err(why) => Err(why),
            };
            match taken {
                Ok(()) => {
                    out.accepted += n;
                    out.accepted_batches += 1;
                }
                Err(why) => {
                    port.stats.rejected.fetch_add(n, Ordering::Relaxed);
                    out.rejected += n;
                    out.rejected_batches += 1;
                    if out.errors.len() < MAX_PUSH_ERRORS {
                        out.errors.push(format!("batch {index}: {why}"));
                    }
                }
            }
            index += 1;
        }
        Ok(Response::new(out))
    }
}

/// Counts an open PushTransitions stream in its run's stats for as long as it lives.
struct OpenStream(Arc<ActorStats>);

impl OpenStream {
    fn new(stats: Arc<ActorStats>) -> OpenStream {
        stats.open_streams.fetch_add(1, Ordering::Relaxed);
        OpenStream(stats)
    }
}

impl Drop for OpenStream {
    fn drop(&mut self) {
        self.0.open_streams.fetch_sub(1, Ordering::Relaxed);
    }
}

impl LearnerService {
    /// Turns an error into its status ([`ApiError`]'s one mapping), counting a refused request.
    fn rejected(&self, e: ApiError) -> Status {
        if e.is_rejection() {
            self.manager
                .counters
                .rejected_requests
                .fetch_add(1, Ordering::Relaxed);
        }
        Status::from(e)
    }

    /// The running run's channel: from memory when it runs, else the store says why not.
    async fn port(&self, id: &str) -> Result<RunPort, Status> {
        if let Some(p) = self.manager.active_port(id) {
            return Ok(p);
        }
        let id = id.to_string();
        self.blocking(move |m| m.port(&id)).await
    }
}
