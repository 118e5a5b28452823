//! The HTTP face of the learner (axum, same process as the gRPC service): the JSON mirror of
//! `gyro.learner.v1.Learner`, Server-Sent Events, Prometheus metrics, health, and the dashboard.
//!
//! | route | what |
//! |---|---|
//! | `GET /` | the dashboard (one self-contained HTML page) |
//! | `GET /healthz` | `{"status":"ok"}` (503 while shutting down) |
//! | `GET /metrics` | Prometheus text format: server counters, each run's step and the newest value of each of its metric keys |
//! | `GET /api/algorithms` | `[{"name","summary","defaults"}…]`: the algorithm registry, each with every setting's default |
//! | `GET /api/runs` | `{"runs":[RUN…]}`, newest first |
//! | `POST /api/runs` | body: a run spec (JSON) → 201 and the RUN |
//! | `GET /api/runs/{id}` | the RUN |
//! | `POST /api/runs/{id}/stop` | stops it (waits up to 10 s) → the RUN |
//! | `POST /api/runs/{id}/act?checkpoint=C` | Act: body `{"observations":[N×9 numbers],"explore":false,"checkpoint":C}` → `{"run_id","actions":[N×2],"policy_version","checkpoint","success_rate"}` (no token needed). C (query or body, optional): `live` (a running run's current policy), `best` (the best evaluation's checkpoint, else the latest), `latest`; absent: live while the run runs, else best. `checkpoint` in the answer says which acted, `policy_version` its update count, `success_rate` a checkpoint's evaluation (null when unknown or live) |
//! | `GET /api/runs/{id}/export?format=onnx&checkpoint=best\|latest` | ExportPolicy: the ONNX file (`application/octet-stream`, `Content-Disposition: attachment; filename="RUNID-ALGO-UPDATES.onnx"`, headers `X-Gyro-Checkpoint`, `X-Gyro-Updates`) |
//! | `GET /api/runs/{id}/controller` | the controller card: `{"run_id","best","latest","latest_evaluation"}` — each checkpoint `{"checkpoint","updates","success_rate","report"}` or null, the newest evaluation `{"step","metrics":{"eval/…":value}}` or null |
//! | `GET /api/runs/{id}/rollout?scenario=step&checkpoint=best\|latest` | a scenario episode driven by the served checkpoint policy: `{"run_id","scenario","checkpoint","updates","success_rate","trajectory":{"t","theta",…}}` (the trajectory as `gyro-server rollout` prints it) |
//! | `GET /api/baselines?run=ID` or `?randomization=P&trials=N` | the classical controllers (fl, pid, fl-i) on the evaluation protocol of a run's environment or of a randomization preset (default none; trials default 200): `{"randomization","run_id","trials","seed","baselines":[{"controller","description","report"}]}` |
//! | `GET /api/serving` | the policy cache: `{"bound_bytes","cached_policies","cached_bytes","loads","load_failures","hits","evictions","invalidations","requests","rows","batches"}` |
//! | `POST /api/runs/{id}/transitions` | one PushTransitions batch: body `{"observations","actions","rewards","next_observations","terminals","truncations"}` (flags as 0/1 numbers) → `{"accepted","rejected","accepted_batches","rejected_batches","errors"}` |
//! | `GET /api/runs/{id}/metrics?key=K[,K…]&after=SEQ&limit=N` | `{"run":ID,"events":[EVENT…]}` |
//! | `GET /api/runs/{id}/events?after=SEQ&key=K[,K…]` | SSE: `run` events (the RUN, first, on every status change and last), `metric` events (an EVENT, SSE id = its sequence number; `Last-Event-ID` resumes after it), then `end` once the run is finished, failed or stopped |
//! | `GET /api/sweeps` | `{"sweeps":[SWEEP…]}`, newest first (without `runs` and `comparison`) |
//! | `POST /api/sweeps` | body: a sweep spec (JSON) → 201 and the SWEEP (with `runs`) |
//! | `GET /api/sweeps/{id}` | the SWEEP with `runs` and `comparison` (the runs so far) |
//! | `POST /api/sweeps/{id}/stop` | stops every run of it that has not ended → the SWEEP |
//!
//! SWEEP = `{"id","name","status","spec","execution","created_unix_ms","updated_unix_ms",
//! "total_runs","counts":{"queued","running","finished","failed","stopped"},"stop_requested"}`
//! plus `"runs":[RUN…]` (by index) and `"comparison"` (`gyro_learner::compare::Comparison`:
//! `methods`, `rows` with per-method `values` (mean, std, n, of) and printed `cells`,
//! `reference_columns`, `success_by_updates`, `success_by_env_steps`, `mae_by_env_steps` (bands:
//! `{"label","points":[{"x","mean","std","n"}]}`), `kl`, `markdown`).
//!
//! RUN = `{"id","spec":{"algo","dataset","offline_steps","online_steps","seed","settings","env"},
//! "status","created_unix_ms","updated_unix_ms","error","step","total_steps","last_seq",
//! "resumes","stop_requested","final_success_rate","sweep":{"id","index"}|null,"external",
//! "worker"}` plus, while it runs, `"actors":{"mode",
//! "act_requests","act_rows","transitions_accepted","transitions_rejected","open_streams",
//! "last_push_unix_ms"}` and, on sim servers, `"sims":{"servers":[{"url","state","failures",
//! "shards"}],"up","waiting","rehomes"}` (`state`: connected, reconnecting, down); EVENT = `{"seq","key","value","step","time"}`
//! (`value` null when not a number).
//!
//! Errors are JSON `{"error": MESSAGE, "code": CODE}`: 400 `invalid_argument` (malformed JSON, an
//! invalid spec, a bad query), 401 `unauthenticated` (a token is configured and a POST lacks
//! `Authorization: Bearer TOKEN`), 403 `forbidden` (a POST from another origin: browsers send
//! `Origin`, and pages elsewhere must not drive this server), 404 `not_found`, 409
//! `failed_precondition` (stopping a finished run, acting or exporting before the run's first
//! checkpoint, `live` on a run that is not running), 500 for a damaged checkpoint (the message
//! names the file),
//! `cancelled` (the call's work was cut off by the server's shutdown), 413 (body over 1 MiB), 415 (a spec that is not `application/json`), 503
//! `unavailable`, 500 `internal` (a bug or a storage failure; logged). The statuses and codes of
//! the API's errors come from one mapping, [`ApiError::http_status`].

use std::convert::Infallible;
use std::fmt::Write as _;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use axum::body::Bytes;
use axum::extract::rejection::{BytesRejection, PathRejection, QueryRejection};
use axum::extract::{DefaultBodyLimit, FromRequestParts, Path, Query, Request, State};
use axum::http::request::Parts;
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::Deserialize;
use serde_json::json;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

use super::auth::Token;
use super::error::ApiError;
use super::grpc::STOP_WAIT;
use super::manager::Manager;
use super::spec::RunSpec;
use super::store::Status;
use super::watch::WatchItem;

/// Largest request body accepted.
pub const MAX_BODY: usize = 1 << 20;
/// Events per `/metrics` page by default, and at most.
const DEFAULT_LIMIT: usize = 10_000;
const MAX_LIMIT: usize = 100_000;

static DASHBOARD: &str = include_str!("dashboard.html");

#[derive(Clone)]
pub struct AppState {
    manager: Arc<Manager>,
    token: Token,
}

/// An error answer: a status and a JSON body.
pub struct HttpError {
    status: StatusCode,
    code: &'static str,
    message: String,
}

impl HttpError {
    fn new(status: StatusCode, code: &'static str, message: impl Into<String>) -> HttpError {
        HttpError {
            status,
            code,
            message: message.into(),
        }
    }

    fn invalid(message: impl Into<String>) -> HttpError {
        HttpError::new(StatusCode::BAD_REQUEST, "invalid_argument", message)
    }
}

/// [`ApiError`]'s one mapping to HTTP (`error.rs`).
impl From<ApiError> for HttpError {
    fn from(e: ApiError) -> Self {
        let (status, code) = e.http_status();
        HttpError::new(status, code, e.message())
    }
}

impl IntoResponse for HttpError {
    fn into_response(self) -> Response {
        let body = Json(json!({"error": self.message, "code": self.code}));
        let mut response = (self.status, body).into_response();
        if self.status == StatusCode::UNAUTHORIZED {
            response
                .headers_mut()
                .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        response
    }
}

fn body_rejection(r: BytesRejection) -> HttpError {
    let status = r.status();
    let code = if status == StatusCode::PAYLOAD_TOO_LARGE {
        "payload_too_large"
    } else {
        "invalid_argument"
    };
    HttpError::new(status, code, r.body_text())
}

fn path_rejection(r: PathRejection) -> HttpError {
    HttpError::invalid(r.body_text())
}

fn query_rejection(r: QueryRejection) -> HttpError {
    HttpError::invalid(r.body_text())
}

/// Present on a request allowed to change something: same origin (or no `Origin`, as from
/// programs) and the configured bearer token, if any.
struct Mutating;

impl FromRequestParts<AppState> for Mutating {
    type Rejection = HttpError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, HttpError> {
        if let Some(origin) = parts.headers.get(header::ORIGIN) {
            let host = parts
                .headers
                .get(header::HOST)
                .and_then(|h| h.to_str().ok());
            let origin_host = origin
                .to_str()
                .ok()
                .and_then(|o| o.split_once("://"))
                .map(|(_, rest)| rest.trim_end_matches('/'));
            if host.is_none() || origin_host != host {
                return Err(HttpError::new(
                    StatusCode::FORBIDDEN,
                    "forbidden",
                    "cross-origin requests may not change runs",
                ));
            }
        }
        let auth = parts
            .headers
            .get(header::AUTHORIZATION)
            .map(|v| v.to_str().unwrap_or("\u{0}"));
        state.token.check(auth).map_err(HttpError::from)?;
        Ok(Mutating)
    }
}

async fn blocking<T, F>(state: &AppState, f: F) -> Result<T, HttpError>
where
    T: Send + 'static,
    F: FnOnce(&Manager) -> Result<T, ApiError> + Send + 'static,
{
    state.manager.blocking(f).await.map_err(HttpError::from)
}

/// The router of every route above, on `manager`.
pub fn router(manager: Arc<Manager>, token: Token) -> Router {
    let state = AppState { manager, token };
    Router::new()
        .route("/", get(dashboard))
        .route("/healthz", get(healthz))
        .route("/metrics", get(prometheus))
        .route("/api/algorithms", get(algorithms))
        .route("/api/runs", get(list_runs).post(start_run))
        .route("/api/runs/{id}", get(get_run))
        .route("/api/runs/{id}/stop", post(stop_run))
        .route("/api/runs/{id}/act", post(act))
        .route("/api/runs/{id}/export", get(export))
        .route("/api/runs/{id}/controller", get(controller))
        .route("/api/runs/{id}/rollout", get(rollout))
        .route("/api/baselines", get(baselines))
        .route("/api/serving", get(serving))
        .route("/api/runs/{id}/transitions", post(push_transitions))
        .route("/api/runs/{id}/metrics", get(metrics))
        .route("/api/runs/{id}/events", get(events))
        .route("/api/sweeps", get(list_sweeps).post(start_sweep))
        .route("/api/sweeps/{id}", get(get_sweep))
        .route("/api/sweeps/{id}/stop", post(stop_sweep))
        .fallback(|| async { HttpError::new(StatusCode::NOT_FOUND, "not_found", "no such route") })
        .method_not_allowed_fallback(|| async {
            HttpError::new(
                StatusCode::METHOD_NOT_ALLOWED,
                "method_not_allowed",
                "this route does not take that method",
            )
        })
        .layer(DefaultBodyLimit::max(MAX_BODY))
        .layer(middleware::from_fn_with_state(
            state.clone(),
            count_requests,
        ))
        .with_state(state)
}

async fn count_requests(State(state): State<AppState>, request: Request, next: Next) -> Response {
    let counters = &state.manager.counters;
    counters.http_requests.fetch_add(1, Ordering::Relaxed);
    let response = next.run(request).await;
    if response.status().is_client_error() {
        counters.rejected_requests.fetch_add(1, Ordering::Relaxed);
    }
    response
}

async fn dashboard() -> impl IntoResponse {
    ([(header::CACHE_CONTROL, "no-cache")], Html(DASHBOARD))
}

async fn healthz(State(state): State<AppState>) -> Response {
    if state.manager.is_shutting_down() {
        (
            StatusCode::SERVICE_UNAVAILABLE,
            Json(json!({"status": "shutting_down"})),
        )
            .into_response()
    } else {
        Json(json!({"status": "ok"})).into_response()
    }
}

/// The algorithm registry: name, one line and the default settings of each (the dashboard's
/// picker; `gyro-server algorithms --json` prints the same).
async fn algorithms() -> Response {
    let all: Vec<serde_json::Value> = gyro_learner::algos::registry::REGISTRY
        .iter()
        .map(crate::commands::algorithms::describe)
        .collect();
    Json(all).into_response()
}

async fn list_runs(State(state): State<AppState>) -> Result<Response, HttpError> {
    let runs = blocking(&state, |m| m.list()).await?;
    Ok(Json(json!({ "runs": runs })).into_response())
}

async fn start_run(
    State(state): State<AppState>,
    _: Mutating,
    headers: HeaderMap,
    body: Result<Bytes, BytesRejection>,
) -> Result<Response, HttpError> {
    let body = spec_body(
        &headers,
        body,
        "a run spec",
        r#"{"algo":"bc","dataset":"fl-noisy","offline_steps":1000}"#,
    )?;
    let spec: RunSpec = serde_json::from_str(&body)
        .map_err(|e| HttpError::invalid(format!("the body is not a valid run spec: {e}")))?;
    let run = blocking(&state, move |m| m.start(&spec)).await?;
    let location = format!("/api/runs/{}", run.row.id);
    Ok((
        StatusCode::CREATED,
        [(header::LOCATION, location)],
        Json(run),
    )
        .into_response())
}

/// The text of a spec's body (`what`, e.g. "a run spec"): 415 unless it is sent as JSON, 400
/// when it is not UTF-8 or empty (the message shows `example`).
fn spec_body(
    headers: &HeaderMap,
    body: Result<Bytes, BytesRejection>,
    what: &str,
    example: &str,
) -> Result<String, HttpError> {
    let body = body.map_err(body_rejection)?;
    require_json(headers, what)?;
    let text = String::from_utf8(body.to_vec())
        .map_err(|_| HttpError::invalid("the body is not UTF-8 text"))?;
    if text.trim().is_empty() {
        return Err(HttpError::invalid(format!(
            "the body must be {what}, e.g. {example}"
        )));
    }
    Ok(text)
}

/// 415 unless the request says its body is JSON.
fn require_json(headers: &HeaderMap, what: &str) -> Result<(), HttpError> {
    let json_type = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| {
            v.split(';')
                .next()
                .is_some_and(|t| t.trim().eq_ignore_ascii_case("application/json"))
        });
    if json_type {
        Ok(())
    } else {
        Err(HttpError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            format!("{what} must be sent as Content-Type: application/json"),
        ))
    }
}

async fn list_sweeps(State(state): State<AppState>) -> Result<Response, HttpError> {
    let sweeps = blocking(&state, |m| m.sweeps()).await?;
    Ok(Json(json!({ "sweeps": sweeps })).into_response())
}

async fn start_sweep(
    State(state): State<AppState>,
    _: Mutating,
    headers: HeaderMap,
    body: Result<Bytes, BytesRejection>,
) -> Result<Response, HttpError> {
    let text = spec_body(
        &headers,
        body,
        "a sweep spec",
        r#"{"name":"s","base":{"algo":"sac","online_steps":1000},"grid":{"seed":[0,1,2]}}"#,
    )?;
    let sweep = blocking(&state, move |m| m.start_sweep(&text)).await?;
    let location = format!("/api/sweeps/{}", sweep.id);
    Ok((
        StatusCode::CREATED,
        [(header::LOCATION, location)],
        Json(sweep),
    )
        .into_response())
}

async fn get_sweep(
    State(state): State<AppState>,
    id: Result<Path<String>, PathRejection>,
) -> Result<Response, HttpError> {
    let Path(id) = id.map_err(path_rejection)?;
    let sweep = blocking(&state, move |m| m.sweep(&id, true)).await?;
    Ok(Json(sweep).into_response())
}

async fn stop_sweep(
    State(state): State<AppState>,
    _: Mutating,
    id: Result<Path<String>, PathRejection>,
) -> Result<Response, HttpError> {
    let Path(id) = id.map_err(path_rejection)?;
    let sweep = blocking(&state, move |m| m.stop_sweep(&id)).await?;
    Ok(Json(sweep).into_response())
}

async fn get_run(
    State(state): State<AppState>,
    id: Result<Path<String>, PathRejection>,
) -> Result<Response, HttpError> {
    let Path(id) = id.map_err(path_rejection)?;
    let run = blocking(&state, move |m| m.get(&id)).await?;
    Ok(Json(run).into_response())
}

async fn stop_run(
    State(state): State<AppState>,
    _: Mutating,
    id: Result<Path<String>, PathRejection>,
) -> Result<Response, HttpError> {
    let Path(id) = id.map_err(path_rejection)?;
    let run_id = id.clone();
    let run = blocking(&state, move |m| m.stop(&run_id)).await?;
    let run = if run.row.status.is_terminal() {
        run
    } else {
        state.manager.wait_settled(&id, STOP_WAIT).await?
    };
    Ok(Json(run).into_response())
}

/// The body as JSON of type `T`, or a 400 that says why.
fn json_body<T: serde::de::DeserializeOwned>(
    body: Result<Bytes, BytesRejection>,
) -> Result<T, HttpError> {
    let body = body.map_err(body_rejection)?;
    serde_json::from_slice(&body).map_err(|e| HttpError::invalid(format!("bad JSON body: {e}")))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ActBody {
    observations: Vec<f32>,
    #[serde(default)]
    explore: bool,
    #[serde(default)]
    checkpoint: Option<String>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CheckpointQuery {
    checkpoint: Option<String>,
}

async fn act(
    State(state): State<AppState>,
    id: Result<Path<String>, PathRejection>,
    query: Result<Query<CheckpointQuery>, QueryRejection>,
    body: Result<Bytes, BytesRejection>,
) -> Result<Response, HttpError> {
    let Path(id) = id.map_err(path_rejection)?;
    let Query(q) = query.map_err(query_rejection)?;
    let body: ActBody = json_body(body)?;
    let checkpoint = match (q.checkpoint, body.checkpoint) {
        (Some(a), Some(b)) if a.trim() != b.trim() => {
            return Err(HttpError::invalid(format!(
                "the query asks for checkpoint `{a}` and the body for `{b}`: give one"
            )))
        }
        (a, b) => a.or(b).unwrap_or_default(),
    };
    let served = state
        .manager
        .act(&id, body.observations, body.explore, &checkpoint)
        .await?;
    Ok(Json(json!({
        "run_id": id,
        "actions": served.actions,
        "policy_version": served.updates,
        "checkpoint": served.checkpoint,
        "success_rate": served.success_rate,
    }))
    .into_response())
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ExportQuery {
    format: Option<String>,
    checkpoint: Option<String>,
}

async fn export(
    State(state): State<AppState>,
    id: Result<Path<String>, PathRejection>,
    query: Result<Query<ExportQuery>, QueryRejection>,
) -> Result<Response, HttpError> {
    let Path(id) = id.map_err(path_rejection)?;
    let Query(q) = query.map_err(query_rejection)?;
    let file = blocking(&state, move |m| {
        m.export_policy(
            &id,
            q.checkpoint.as_deref().unwrap_or(""),
            q.format.as_deref().unwrap_or(""),
        )
    })
    .await?;
    let disposition = format!("attachment; filename=\"{}\"", file.file_name);
    Ok((
        [
            (header::CONTENT_TYPE, "application/octet-stream".to_string()),
            (header::CONTENT_DISPOSITION, disposition),
            (
                header::HeaderName::from_static("x-gyro-checkpoint"),
                file.checkpoint.to_string(),
            ),
            (
                header::HeaderName::from_static("x-gyro-updates"),
                file.updates.to_string(),
            ),
        ],
        file.bytes,
    )
        .into_response())
}

async fn controller(
    State(state): State<AppState>,
    id: Result<Path<String>, PathRejection>,
) -> Result<Response, HttpError> {
    let Path(id) = id.map_err(path_rejection)?;
    let card = blocking(&state, move |m| m.controller(&id)).await?;
    Ok(Json(card).into_response())
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RolloutQuery {
    scenario: Option<String>,
    checkpoint: Option<String>,
}

async fn rollout(
    State(state): State<AppState>,
    id: Result<Path<String>, PathRejection>,
    query: Result<Query<RolloutQuery>, QueryRejection>,
) -> Result<Response, HttpError> {
    let Path(id) = id.map_err(path_rejection)?;
    let Query(q) = query.map_err(query_rejection)?;
    let episode = state
        .manager
        .rollout(
            &id,
            q.scenario.as_deref().unwrap_or("step"),
            q.checkpoint.as_deref().unwrap_or(""),
        )
        .await?;
    Ok(Json(episode).into_response())
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct BaselinesQuery {
    run: Option<String>,
    randomization: Option<String>,
    trials: Option<usize>,
}

async fn baselines(
    State(state): State<AppState>,
    query: Result<Query<BaselinesQuery>, QueryRejection>,
) -> Result<Response, HttpError> {
    let Query(q) = query.map_err(query_rejection)?;
    let trials = q.trials.unwrap_or(gyro_sim::eval::DEFAULT_TRIALS);
    let table = blocking(&state, move |m| {
        m.baselines(q.run.as_deref(), q.randomization.as_deref(), trials)
    })
    .await?;
    Ok(Json(table).into_response())
}

async fn serving(State(state): State<AppState>) -> Response {
    Json(state.manager.serving.view()).into_response()
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TransitionsBody {
    observations: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    next_observations: Vec<f32>,
    terminals: Vec<u8>,
    truncations: Vec<u8>,
}

async fn push_transitions(
    State(state): State<AppState>,
    _: Mutating,
    id: Result<Path<String>, PathRejection>,
    body: Result<Bytes, BytesRejection>,
) -> Result<Response, HttpError> {
    let Path(id) = id.map_err(path_rejection)?;
    let b: TransitionsBody = json_body(body)?;
    let run = id.clone();
    let port = blocking(&state, move |m| m.port(&run)).await?;
    if port.mode != gyro_learner::actors::ActorMode::Remote {
        return Err(ApiError::Conflict(format!(
            "run {id} steps its own environments and takes no transitions (start it with the \
             setting actors=remote)"
        ))
        .into());
    }
    let n = b.rewards.len() as u64;
    let columns = gyro_learner::TransitionColumns {
        observations: b.observations,
        actions: b.actions,
        rewards: b.rewards,
        next_observations: b.next_observations,
        terminals: b.terminals,
        truncations: b.truncations,
    };
    let taken = match super::actors::check_batch(columns) {
        Ok(c) => port.push(c).await.map_err(|e| e.message().to_string()),
        Err(why) => Err(why),
    };
    let ok = taken.is_ok();
    let (accepted, rejected, errors) = match taken {
        Ok(()) => (n, 0, vec![]),
        Err(why) => {
            port.stats.rejected.fetch_add(n, Ordering::Relaxed);
            (0, n, vec![format!("batch 0: {why}")])
        }
    };
    Ok(Json(json!({
        "accepted": accepted,
        "rejected": rejected,
        "accepted_batches": u64::from(ok),
        "rejected_batches": u64::from(!ok),
        "errors": errors,
    }))
    .into_response())
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct MetricsQuery {
    key: Option<String>,
    after: Option<u64>,
    limit: Option<usize>,
}

fn keys(key: Option<&str>) -> Vec<String> {
    key.map(|k| {
        k.split(',')
            .map(str::trim)
            .filter(|k| !k.is_empty())
            .map(str::to_string)
            .collect()
    })
    .unwrap_or_default()
}

async fn metrics(
    State(state): State<AppState>,
    id: Result<Path<String>, PathRejection>,
    query: Result<Query<MetricsQuery>, QueryRejection>,
) -> Result<Response, HttpError> {
    let Path(id) = id.map_err(path_rejection)?;
    let Query(q) = query.map_err(query_rejection)?;
    let limit = q.limit.unwrap_or(DEFAULT_LIMIT);
    if !(1..=MAX_LIMIT).contains(&limit) {
        return Err(HttpError::invalid(format!(
            "limit must be in 1..={MAX_LIMIT}"
        )));
    }
    let keys = keys(q.key.as_deref());
    let after = q.after.unwrap_or(0);
    let run = id.clone();
    let events = blocking(&state, move |m| m.events(&run, after, &keys, limit)).await?;
    Ok(Json(json!({"run": id, "events": events})).into_response())
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct EventsQuery {
    after: Option<u64>,
    key: Option<String>,
}

async fn events(
    State(state): State<AppState>,
    id: Result<Path<String>, PathRejection>,
    query: Result<Query<EventsQuery>, QueryRejection>,
    headers: HeaderMap,
) -> Result<Response, HttpError> {
    let Path(id) = id.map_err(path_rejection)?;
    let Query(q) = query.map_err(query_rejection)?;
    let after = match headers.get("last-event-id") {
        Some(v) => v
            .to_str()
            .ok()
            .and_then(|s| s.trim().parse::<u64>().ok())
            .ok_or_else(|| HttpError::invalid("Last-Event-ID must be a sequence number"))?,
        None => q.after.unwrap_or(0),
    };
    let mut rx = state
        .manager
        .watch(&id, after, keys(q.key.as_deref()), true)?;
    let (tx, out) = mpsc::channel::<Result<Event, Infallible>>(64);
    tokio::spawn(async move {
        // The watch ends after the run's terminal state, or early when the server shuts down;
        // only the first gets `end` (without it, browsers reconnect with Last-Event-ID).
        let mut ended = false;
        while let Some(item) = rx.recv().await {
            let event = match item {
                WatchItem::Event(e) => Event::default()
                    .id(e.seq.to_string())
                    .event("metric")
                    .json_data(&e),
                WatchItem::Run(v) => {
                    ended = v.row.status.is_terminal();
                    Event::default().event("run").json_data(&*v)
                }
            };
            let Ok(event) = event else { continue };
            if tx.send(Ok(event)).await.is_err() {
                return;
            }
        }
        if ended {
            let _ = tx.send(Ok(Event::default().event("end").data("end"))).await;
        }
    });
    Ok(Sse::new(ReceiverStream::new(out))
        .keep_alive(KeepAlive::new().interval(Duration::from_secs(15)))
        .into_response())
}

fn label(value: &str) -> String {
    value
        .replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

fn number(v: Option<f64>) -> String {
    match v {
        None => "NaN".into(),
        Some(v) if v.is_nan() => "NaN".into(),
        Some(v) if v == f64::INFINITY => "+Inf".into(),
        Some(v) if v == f64::NEG_INFINITY => "-Inf".into(),
        Some(v) if v == 0.0 || (1e-6..1e15).contains(&v.abs()) => format!("{v}"),
        Some(v) => format!("{v:e}"),
    }
}

/// The Prometheus text exposition of the server and its runs.
async fn prometheus(State(state): State<AppState>) -> Result<Response, HttpError> {
    let (runs, latest) = blocking(&state, |m| Ok((m.list()?, m.latest_values()?))).await?;
    let m = &state.manager;
    let c = &m.counters;
    let mut out = String::new();
    let mut metric = |name: &str, kind: &str, help: &str, lines: Vec<(String, String)>| {
        let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} {kind}");
        for (labels, value) in lines {
            let _ = writeln!(out, "{name}{labels} {value}");
        }
    };
    let plain = |v: u64| vec![(String::new(), v.to_string())];
    metric(
        "gyro_uptime_seconds",
        "gauge",
        "Seconds since this server started.",
        vec![(String::new(), format!("{:.3}", m.uptime().as_secs_f64()))],
    );
    metric(
        "gyro_max_runs",
        "gauge",
        "Runs this server trains at once (--max-runs).",
        plain(m.max_runs() as u64),
    );
    metric(
        "gyro_runs",
        "gauge",
        "Runs in the store by status.",
        Status::ALL
            .iter()
            .map(|s| {
                let n = runs.iter().filter(|r| r.row.status == *s).count();
                (format!("{{status=\"{}\"}}", s.as_str()), n.to_string())
            })
            .collect(),
    );
    for (name, help, v) in [
        (
            "gyro_runs_created_total",
            "Runs created since start.",
            &c.runs_created,
        ),
        (
            "gyro_runs_resumed_total",
            "Interrupted runs resumed at start.",
            &c.runs_resumed,
        ),
        (
            "gyro_runs_finished_total",
            "Runs finished since start.",
            &c.runs_finished,
        ),
        (
            "gyro_runs_failed_total",
            "Runs failed since start.",
            &c.runs_failed,
        ),
        (
            "gyro_runs_stopped_total",
            "Runs stopped since start.",
            &c.runs_stopped,
        ),
        (
            "gyro_metric_events_total",
            "Metric events stored since start.",
            &c.metric_events,
        ),
        (
            "gyro_http_requests_total",
            "HTTP requests served.",
            &c.http_requests,
        ),
        (
            "gyro_grpc_requests_total",
            "gRPC learner calls served.",
            &c.grpc_requests,
        ),
        (
            "gyro_rejected_requests_total",
            "HTTP 4xx answers and gRPC calls refused for bad input or authentication.",
            &c.rejected_requests,
        ),
    ] {
        metric(name, "counter", help, plain(v.load(Ordering::Relaxed)));
    }
    let cache = m.serving.view();
    for (name, help, v) in [
        (
            "gyro_policy_cache_loads_total",
            "Checkpoint policies loaded for Act.",
            cache.loads,
        ),
        (
            "gyro_policy_cache_load_failures_total",
            "Checkpoint policies that failed to load (damaged files, another version).",
            cache.load_failures,
        ),
        (
            "gyro_policy_cache_hits_total",
            "Act requests served by an already loaded (or loading) policy.",
            cache.hits,
        ),
        (
            "gyro_policy_cache_evictions_total",
            "Policies unloaded to stay within --policy-cache.",
            cache.evictions,
        ),
        (
            "gyro_policy_cache_invalidations_total",
            "Policies unloaded because a newer best or latest checkpoint replaced them.",
            cache.invalidations,
        ),
        (
            "gyro_serving_requests_total",
            "Act requests answered from checkpoints.",
            cache.requests,
        ),
        (
            "gyro_serving_rows_total",
            "Observation rows in them.",
            cache.rows,
        ),
        (
            "gyro_serving_batches_total",
            "Forward passes that answered them (concurrent requests share one).",
            cache.batches,
        ),
    ] {
        metric(name, "counter", help, plain(v));
    }
    for (name, help, v) in [
        (
            "gyro_policy_cache_policies",
            "Checkpoint policies loaded now.",
            cache.cached_policies as u64,
        ),
        (
            "gyro_policy_cache_bytes",
            "Their checkpoint files' size.",
            cache.cached_bytes,
        ),
        (
            "gyro_policy_cache_bound_bytes",
            "The cache's bound (--policy-cache).",
            cache.bound_bytes,
        ),
    ] {
        metric(name, "gauge", help, plain(v));
    }
    metric(
        "gyro_watchers",
        "gauge",
        "Open metric streams (WatchRun and SSE).",
        vec![(
            String::new(),
            c.watchers.load(Ordering::Relaxed).to_string(),
        )],
    );
    metric(
        "gyro_run_step",
        "gauge",
        "Updates done by a run.",
        runs.iter()
            .map(|r| {
                (
                    format!(
                        "{{run=\"{}\",algo=\"{}\",status=\"{}\"}}",
                        label(&r.row.id),
                        label(&r.row.spec.algo),
                        r.row.status.as_str()
                    ),
                    r.row.step.to_string(),
                )
            })
            .collect(),
    );
    metric(
        "gyro_run_total_steps",
        "gauge",
        "Updates a run plans in all.",
        runs.iter()
            .map(|r| {
                (
                    format!("{{run=\"{}\"}}", label(&r.row.id)),
                    r.row.total_steps.to_string(),
                )
            })
            .collect(),
    );
    metric(
        "gyro_run_metric",
        "gauge",
        "Newest value of each metric key of each run (train/…, eval/…, trqam/…).",
        latest
            .iter()
            .map(|(run, key, v)| {
                (
                    format!("{{run=\"{}\",key=\"{}\"}}", label(run), label(key)),
                    number(*v),
                )
            })
            .collect(),
    );
    Ok((
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        out,
    )
        .into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prometheus_values_and_labels_are_escaped() {
        assert_eq!(label("a\"b\\c\nd"), "a\\\"b\\\\c\\nd");
        assert_eq!(number(None), "NaN");
        assert_eq!(number(Some(f64::INFINITY)), "+Inf");
        assert_eq!(number(Some(0.5)), "0.5");
        assert_eq!(number(Some(-2.5e-9)), "-2.5e-9");
        assert_eq!(number(Some(1e300)).parse::<f64>().unwrap(), 1e300);
        assert_eq!(keys(Some("a, b,,")), ["a", "b"]);
    }
}
