//! A worker of an external sweep, as `gyro-server train --sweep FILE --index I --learner URL
//! --sweep-id ID` runs it (one index of a Kubernetes Indexed Job, or a compose container): it
//! claims run I from the learner service, reports every metric event as it is measured, then the
//! final report — so the learner's dashboard, `GET /api/sweeps/{id}` and `gyroctl` see the run as
//! if it trained there.
//!
//! Failure handling: calls that fail because the learner is unreachable or restarting
//! (UNAVAILABLE, a transport error) are retried with backoff for up to [`RETRY_FOR`]; any other
//! status ends the run — NOT_FOUND (no such sweep), UNAUTHENTICATED (no or another token),
//! INVALID_ARGUMENT (an index outside the sweep, a sweep file that differs), FAILED_PRECONDITION
//! (the run was stopped or already ended). A stopped run ends the trainer as cancelled, so a
//! worker of a stopped sweep exits at its next report. A worker that dies is restarted by its Job
//! and claims again with its latest checkpoint's step: the learner drops what was measured after
//! that step, exactly as a local resume does.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use gyro_learner::run::RunSpec;
use gyro_learner::train::{MetricEvent, MetricSink};
use gyro_learner::LearnerError;
use gyro_proto::learner::v1 as pb;
use gyro_proto::learner::v1::learner_client::LearnerClient;
use gyro_sim::EvalReport;
use tonic::metadata::MetadataValue;
use tonic::transport::Channel;

/// How long a call keeps retrying while the learner is unreachable.
pub const RETRY_FOR: Duration = Duration::from_secs(120);
/// Events sent in one ReportMetrics call at most.
const REPORT_BATCH: usize = 10_000;

/// The learner a worker reports to, and the run it claimed.
pub struct Reporter {
    runtime: tokio::runtime::Runtime,
    client: LearnerClient<Channel>,
    token: Option<MetadataValue<tonic::metadata::Ascii>>,
    pub run_id: String,
}

/// Why a worker ends without training, when retrying cannot change it. `gyro-server` exits with
/// status 3 on [`WorkerEnd::Refused`] (2 on other errors), so a Job's pod failure policy can fail
/// the index at once; `train` ends successfully on [`WorkerEnd::AlreadyFinished`].
#[derive(Debug)]
pub enum WorkerEnd {
    /// The learner refused the worker for good: no or another token, no such sweep, another
    /// sweep file, the run stopped or ended otherwise than finished.
    Refused(String),
    /// The run was already trained and reported (by an earlier try of this index).
    AlreadyFinished(String),
}

impl std::fmt::Display for WorkerEnd {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            WorkerEnd::Refused(m) | WorkerEnd::AlreadyFinished(m) => f.write_str(m),
        }
    }
}

impl std::error::Error for WorkerEnd {}

/// Set by SIGTERM or SIGINT: the run ends at its next update (it resumes from its latest
/// checkpoint when started again), so `docker stop` and pod deletion stop a worker at once.
static INTERRUPTED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    INTERRUPTED.store(true, Ordering::SeqCst);
}

/// Installs the SIGTERM / SIGINT handler that sets [`interrupted`].
pub fn stop_on_signals() {
    let handler = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGTERM, handler);
        libc::signal(libc::SIGINT, handler);
    }
}

/// Whether SIGTERM or SIGINT arrived (after [`stop_on_signals`]).
pub fn interrupted() -> bool {
    INTERRUPTED.load(Ordering::SeqCst)
}

/// A status as a person reads it: `Unauthenticated: this server requires …`.
fn describe(s: &tonic::Status) -> String {
    format!("{:?}: {}", s.code(), s.message())
}

fn transient(status: &tonic::Status) -> bool {
    matches!(
        status.code(),
        tonic::Code::Unavailable | tonic::Code::Unknown | tonic::Code::DeadlineExceeded
    )
}

impl Reporter {
    /// Connects to the learner at `url` and claims run `index` of `sweep_id` with this worker's
    /// spec of it; `resume_step` is the worker's latest checkpoint (None: it starts over).
    pub fn claim(
        url: &str,
        token: Option<&str>,
        sweep_id: &str,
        index: u32,
        spec: &RunSpec,
        worker: &str,
        resume_step: Option<u64>,
    ) -> anyhow::Result<Reporter> {
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .context("cannot start the reporter's runtime")?;
        let endpoint = Channel::from_shared(url.to_string())
            .with_context(|| format!("--learner `{url}` is not a URL"))?
            .connect_timeout(Duration::from_secs(5))
            .timeout(Duration::from_secs(60));
        // A lazy channel spawns its connection task on the current runtime.
        let client = LearnerClient::new(runtime.block_on(async { endpoint.connect_lazy() }))
            .max_decoding_message_size(crate::learner_service::MAX_MESSAGE_BYTES);
        let token = token
            .map(|t| {
                MetadataValue::try_from(format!("Bearer {t}"))
                    .context("the token is not valid in a header")
            })
            .transpose()?;
        let mut reporter = Reporter {
            runtime,
            client,
            token,
            run_id: String::new(),
        };
        let request = pb::ClaimSweepRunRequest {
            sweep_id: sweep_id.to_string(),
            index,
            spec_json: serde_json::to_string(spec)?,
            worker: worker.to_string(),
            resume_step,
        };
        let run = reporter
            .call(
                "ClaimSweepRun",
                |mut c, r| async move { c.claim_sweep_run(r).await },
                request,
            )
            .map_err(|s| {
                let what = format!(
                    "cannot claim run {index} of {sweep_id} at {url}: {}",
                    describe(&s)
                );
                if s.code() == tonic::Code::FailedPrecondition
                    && s.message().contains("already finished")
                {
                    anyhow::Error::new(WorkerEnd::AlreadyFinished(what))
                } else if transient(&s) {
                    anyhow::anyhow!(what)
                } else {
                    anyhow::Error::new(WorkerEnd::Refused(what))
                }
            })?;
        reporter.run_id = run.id;
        Ok(reporter)
    }

    /// One call, with the token, retried while the learner is unreachable.
    fn call<Req, Resp, F, Fut>(
        &mut self,
        what: &str,
        f: F,
        request: Req,
    ) -> Result<Resp, tonic::Status>
    where
        Req: Clone,
        F: Fn(LearnerClient<Channel>, tonic::Request<Req>) -> Fut,
        Fut: std::future::Future<Output = Result<tonic::Response<Resp>, tonic::Status>>,
    {
        let deadline = Instant::now() + RETRY_FOR;
        let mut wait = Duration::from_millis(200);
        loop {
            let mut req = tonic::Request::new(request.clone());
            if let Some(t) = &self.token {
                req.metadata_mut().insert("authorization", t.clone());
            }
            let result = self.runtime.block_on(f(self.client.clone(), req));
            match result {
                Ok(r) => return Ok(r.into_inner()),
                Err(s) if transient(&s) && Instant::now() < deadline => {
                    tracing::warn!("{what}: {} — retrying in {wait:?}", s.message());
                    std::thread::sleep(wait);
                    wait = (wait * 2).min(Duration::from_secs(5));
                }
                Err(s) => return Err(s),
            }
        }
    }

    /// Reports the run's final evaluation (finished) or why it failed.
    pub fn finish(&mut self, outcome: Result<&EvalReport, String>) -> anyhow::Result<()> {
        let (report_json, error) = match outcome {
            Ok(r) => (serde_json::to_string(r)?, String::new()),
            Err(e) => (String::new(), e),
        };
        let request = pb::FinishSweepRunRequest {
            run_id: self.run_id.clone(),
            report_json,
            error,
        };
        self.call(
            "FinishSweepRun",
            |mut c, r| async move { c.finish_sweep_run(r).await },
            request,
        )
        .map(|_| ())
        .map_err(|s| anyhow::anyhow!("cannot report the end of {}: {}", self.run_id, describe(&s)))
    }
}

impl MetricSink for Reporter {
    fn record(&mut self, events: &[MetricEvent]) -> gyro_learner::Result<()> {
        for chunk in events.chunks(REPORT_BATCH) {
            let request = pb::ReportMetricsRequest {
                run_id: self.run_id.clone(),
                events: chunk
                    .iter()
                    .map(|e| pb::MetricEvent {
                        seq: 0,
                        key: e.key.clone(),
                        value: e.value,
                        step: e.step,
                        time: e.time,
                    })
                    .collect(),
            };
            match self.call(
                "ReportMetrics",
                |mut c, r| async move { c.report_metrics(r).await },
                request,
            ) {
                Ok(_) => {}
                // Stopped (StopRun / StopSweep): end the trainer as a stop.
                Err(s) if s.code() == tonic::Code::FailedPrecondition => {
                    tracing::info!("{}: {}", self.run_id, s.message());
                    return Err(LearnerError::Cancelled);
                }
                Err(s) => {
                    return Err(LearnerError::Invalid(format!(
                        "reporting to the learner failed: {}",
                        describe(&s)
                    )))
                }
            }
        }
        Ok(())
    }
}

/// A sink that reports when there is a reporter.
pub struct OptionalSink<'a>(pub Option<&'a mut Reporter>);

impl MetricSink for OptionalSink<'_> {
    fn record(&mut self, events: &[MetricEvent]) -> gyro_learner::Result<()> {
        match &mut self.0 {
            Some(r) => r.record(events),
            None => Ok(()),
        }
    }
}
