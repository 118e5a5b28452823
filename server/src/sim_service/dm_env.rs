//! [`DmEnvService`]: DeepMind's environment protocol, `dm_env_rpc.v1.Environment`, on the sim
//! server, so that the `dm-env-rpc` package's clients (`DmEnvAdaptor`, a `dm_env.Environment`)
//! drive a gyroscope without generated stubs of our own protocol.
//!
//! It is a thin layer over [`SimService`]: a *world* is one batch created, reset, stepped and
//! closed through the simulator's own `Simulator` calls, so validation, limits, determinism and
//! error codes are the simulator's (`proto/proto/gyro/sim/v1/sim.proto`), and a world's
//! observations equal an in-process `gyro_sim::BatchEnv` of the same seed and config bit for bit.
//!
//! # Mapping
//! - **CreateWorld** settings (tensors, all optional; any other name is INVALID_ARGUMENT naming
//!   it): `seed` (integer scalar ≥ 0, default 0), `count` (instances, integer scalar, default 1),
//!   `env_config_json` (string scalar: `gyro_sim::EnvConfig` JSON, default `""` = defaults),
//!   `randomization` (string scalar: `none`, `report` or `original-code`; merged into the config,
//!   a conflicting `randomization` in the JSON is INVALID_ARGUMENT). Returns `world-N`.
//! - **JoinWorld** (no settings accepted) returns the specs: action UID 1 `action`, float32,
//!   shape `[2]` (`[count, 2]` when count > 1), bounds [−1, 1] (no bounds when the config turns
//!   `saturate_actions` off); observation UID 1 `observation`, float32 `[9]` (`[count, 9]`), no
//!   bounds (velocities can exceed ±1 with `clip_velocities` off); observation UID 2 `reward`,
//!   float32 `[]` (`[count]`), the name `DmEnvAdaptor` routes to `TimeStep.reward`. There is no
//!   `discount` observation: the adaptor derives it from the state (INTERRUPTED → 1, the right
//!   value for a time limit). One agent per world: a second join is FAILED_PRECONDITION.
//! - **Step**: from a non-RUNNING state (just joined, after Reset or after an episode's end) the
//!   actions are ignored, every instance starts a new episode (`BatchEnv::reset`) and the state
//!   is RUNNING; from RUNNING the action is required and applied. The step that reaches the
//!   configured `episode_steps` (110 by default) answers INTERRUPTED with the final observation
//!   and reward: episodes are only ever truncated, never terminated (TERMINATED is never sent).
//!   So `DmEnvAdaptor.reset()` gives FIRST, and the 110th `step` gives LAST with discount 1.
//! - **Reset** (no settings) ends the sequence: the next Step starts a new one. Returns the specs.
//! - **ResetWorld** (setting `seed`, optional): a new seed replaces the batch by a fresh one of
//!   the same count and config (created first, so a failure changes nothing). From the joined
//!   connection it acts as Reset; from another one, a joined agent in the middle of a sequence
//!   gets INTERRUPTED (its last observation again, reward 0, actions ignored) on its next Step.
//!   The response does not wait for that step (the protocol's blocking is not implemented).
//! - **LeaveWorld** ends the join (a no-op when not joined). **DestroyWorld** closes the batch;
//!   refused (FAILED_PRECONDITION) on the connection joined to it; an agent joined on another
//!   connection gets NOT_FOUND on its next request and is no longer joined.
//!
//! # Batches
//! The protocol has one agent per connection and no batch axis, so a world's `count` instances
//! are one agent with a leading dimension `count` on the action, the observation and the reward
//! (dropped when count = 1, so a single gyroscope has the plain `[2]`/`[9]`/`[]` shapes). The
//! state is one for all instances: they start together and have the same fixed episode length,
//! so they end on the same step (the server checks it and reports INTERNAL if they ever did
//! not).
//!
//! # Lifetime
//! Worlds are server-side objects any connection may join or destroy by name, but they belong to
//! the stream that created them: when it ends (however), its worlds are destroyed, and the join
//! of a stream that ends is left. So a client that forgets DestroyWorld cannot leak batches past
//! its connection. Worlds count against the simulator's limits (`--max-batches`,
//! `--max-instances`, `--max-total-instances`: RESOURCE_EXHAUSTED) like any batch.
//!
//! # Errors
//! A failed request answers `EnvironmentResponse.error` (a `google.rpc.Status`), has no effect,
//! and the stream stays open: INVALID_ARGUMENT (unknown setting, bad setting type, a request
//! with no payload, unknown UID, missing action, wrong dtype or shape, non-finite or
//! out-of-bounds action, invalid `env_config_json`, count 0), NOT_FOUND (unknown or destroyed
//! world), FAILED_PRECONDITION (Step/Reset before JoinWorld, a second join, destroying the joined
//! world), RESOURCE_EXHAUSTED (the simulator's limits), UNIMPLEMENTED (extension requests).

use std::collections::{HashMap, HashSet};
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex as StdMutex};

use gyro_proto::dm_env_rpc::v1 as dm;
use gyro_proto::dm_env_rpc::v1::environment_server::Environment;
use gyro_proto::google::rpc::Status as RpcStatus;
use gyro_proto::sim::v1 as pb;
use gyro_proto::sim::v1::simulator_server::Simulator;
use gyro_sim::{EnvConfig, Randomization, ACT_DIM, OBS_DIM};
use tokio::sync::{mpsc, watch, Mutex};
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};

use super::SimService;

/// UID of the `action` spec.
pub const ACTION_UID: u64 = 1;
/// UID of the `observation` spec.
pub const OBSERVATION_UID: u64 = 1;
/// UID of the `reward` spec.
pub const REWARD_UID: u64 = 2;
/// Responses a stream buffers for a client that does not read them yet.
const STREAM_BUFFER: usize = 64;
const CREATE_SETTINGS: &str = "count, env_config_json, randomization, seed";

/// What one agent (the joined connection) and the world share; one agent at most.
struct WorldState {
    batch_id: u64,
    /// The joined connection's id.
    joined: Option<u64>,
    /// The latest StepResponse said RUNNING.
    running: bool,
    /// A ResetWorld from another connection interrupted the running sequence: the agent's next
    /// step answers INTERRUPTED.
    interrupt_pending: bool,
    /// Observations of the latest step (sent again with that INTERRUPTED).
    last_observations: Vec<f32>,
    destroyed: bool,
}

struct World {
    name: String,
    count: usize,
    /// The config as created (`randomization` merged), for a ResetWorld with a new seed.
    env_config_json: String,
    /// Action bounds are enforced (saturate_actions on).
    bounded: bool,
    specs: dm::ActionObservationSpecs,
    state: Mutex<WorldState>,
}

struct Inner {
    sim: SimService,
    worlds: StdMutex<HashMap<String, Arc<World>>>,
    next_world: AtomicU64,
    next_connection: AtomicU64,
    /// Becomes true when the server shuts down: open streams end.
    shutdown: watch::Sender<bool>,
}

/// `dm_env_rpc.v1.Environment` over a [`SimService`] (sharing its batches and limits). Cheap to
/// clone (shared).
#[derive(Clone)]
pub struct DmEnvService {
    inner: Arc<Inner>,
}

fn registry(inner: &Inner) -> std::sync::MutexGuard<'_, HashMap<String, Arc<World>>> {
    // The map holds no invariant a panic could break halfway; keep serving.
    inner.worlds.lock().unwrap_or_else(|e| e.into_inner())
}

/// One `Process` stream: its join and the worlds it created (destroyed when it ends).
struct Connection {
    service: DmEnvService,
    id: u64,
    joined: Option<Arc<World>>,
    created: HashSet<String>,
}

impl Drop for Connection {
    fn drop(&mut self) {
        let joined = self.joined.take();
        let created: Vec<String> = self.created.drain().collect();
        if joined.is_none() && created.is_empty() {
            return;
        }
        let (service, id) = (self.service.clone(), self.id);
        // The world locks are async: clean up on the runtime (absent only when the process ends).
        if let Ok(handle) = tokio::runtime::Handle::try_current() {
            handle.spawn(async move {
                if let Some(world) = joined {
                    leave(&world, id).await;
                }
                for name in created {
                    service.destroy(&name).await;
                }
            });
        }
    }
}

async fn leave(world: &World, connection: u64) {
    let mut s = world.state.lock().await;
    if s.joined == Some(connection) {
        s.joined = None;
        s.running = false;
        s.interrupt_pending = false;
    }
}

fn float_spec(name: &str, shape: Vec<i32>, bounds: Option<(f32, f32)>) -> dm::TensorSpec {
    let value = |v: f32| dm::tensor_spec::Value {
        payload: Some(dm::tensor_spec::value::Payload::Floats(
            dm::tensor::FloatArray { array: vec![v] },
        )),
    };
    dm::TensorSpec {
        name: name.to_string(),
        shape,
        dtype: dm::DataType::Float as i32,
        min: bounds.map(|b| value(b.0)),
        max: bounds.map(|b| value(b.1)),
    }
}

/// The leading dimension of every tensor: none for one instance, `[count]` otherwise.
fn lead(count: usize) -> Vec<i32> {
    if count == 1 {
        vec![]
    } else {
        // count ≤ gyro_sim's MAX_BATCH (2^22), far below i32::MAX.
        vec![count as i32]
    }
}

fn with_dim(mut shape: Vec<i32>, d: usize) -> Vec<i32> {
    shape.push(d as i32);
    shape
}

fn world_specs(count: usize, bounded: bool) -> dm::ActionObservationSpecs {
    let l = lead(count);
    dm::ActionObservationSpecs {
        actions: HashMap::from([(
            ACTION_UID,
            float_spec(
                "action",
                with_dim(l.clone(), ACT_DIM),
                bounded.then_some((-1.0, 1.0)),
            ),
        )]),
        observations: HashMap::from([
            (
                OBSERVATION_UID,
                float_spec("observation", with_dim(l.clone(), OBS_DIM), None),
            ),
            (REWARD_UID, float_spec("reward", l, None)),
        ]),
    }
}

fn payload_kind(t: &dm::Tensor) -> &'static str {
    use dm::tensor::Payload as P;
    match &t.payload {
        None => "no payload",
        Some(P::Floats(_)) => "floats",
        Some(P::Doubles(_)) => "doubles",
        Some(P::Int8s(_)) => "int8s",
        Some(P::Int32s(_)) => "int32s",
        Some(P::Int64s(_)) => "int64s",
        Some(P::Uint8s(_)) => "uint8s",
        Some(P::Uint32s(_)) => "uint32s",
        Some(P::Uint64s(_)) => "uint64s",
        Some(P::Bools(_)) => "bools",
        Some(P::Strings(_)) => "strings",
        Some(P::Protos(_)) => "protos",
    }
}

/// A setting must be one element (a scalar, or a shape of ones).
fn check_scalar(name: &str, t: &dm::Tensor, len: usize) -> Result<(), Status> {
    if len != 1 || t.shape.iter().any(|&d| d != 1 && d >= 0) {
        return Err(Status::invalid_argument(format!(
            "setting `{name}` must be a scalar, got {len} elements of shape {:?}",
            t.shape
        )));
    }
    Ok(())
}

/// An integer scalar setting, any integer payload, not negative.
fn setting_u64(name: &str, t: &dm::Tensor) -> Result<u64, Status> {
    use dm::tensor::Payload as P;
    let negative = || Status::invalid_argument(format!("setting `{name}` must not be negative"));
    let values: Vec<i128> = match &t.payload {
        Some(P::Int8s(a)) => a.array.iter().map(|&b| b as i8 as i128).collect(),
        Some(P::Uint8s(a)) => a.array.iter().map(|&b| b as i128).collect(),
        Some(P::Int32s(a)) => a.array.iter().map(|&v| v as i128).collect(),
        Some(P::Int64s(a)) => a.array.iter().map(|&v| v as i128).collect(),
        Some(P::Uint32s(a)) => a.array.iter().map(|&v| v as i128).collect(),
        Some(P::Uint64s(a)) => a.array.iter().map(|&v| v as i128).collect(),
        _ => {
            return Err(Status::invalid_argument(format!(
                "setting `{name}` must be an integer scalar, got {}",
                payload_kind(t)
            )))
        }
    };
    check_scalar(name, t, values.len())?;
    u64::try_from(values[0]).map_err(|_| negative())
}

/// A string scalar setting.
fn setting_string(name: &str, t: &dm::Tensor) -> Result<String, Status> {
    match &t.payload {
        Some(dm::tensor::Payload::Strings(a)) => {
            check_scalar(name, t, a.array.len())?;
            Ok(a.array[0].clone())
        }
        _ => Err(Status::invalid_argument(format!(
            "setting `{name}` must be a string scalar, got {}",
            payload_kind(t)
        ))),
    }
}

/// Settings sorted by name, so the first bad one reported does not depend on hash order.
fn sorted(settings: &HashMap<String, dm::Tensor>) -> Vec<(&String, &dm::Tensor)> {
    let mut v: Vec<_> = settings.iter().collect();
    v.sort_unstable_by_key(|(k, _)| k.as_str());
    v
}

fn no_settings(what: &str, settings: &HashMap<String, dm::Tensor>) -> Result<(), Status> {
    match sorted(settings).first() {
        Some((k, _)) => Err(Status::invalid_argument(format!(
            "unknown {what} setting `{k}` (this server takes none)"
        ))),
        None => Ok(()),
    }
}

/// `env_config_json` with the `randomization` setting merged in.
fn merge_randomization(json: &str, preset: &str) -> Result<String, Status> {
    let preset: Randomization = preset
        .parse()
        .map_err(|e: gyro_sim::SimError| Status::invalid_argument(e.to_string()))?;
    let mut value = if json.trim().is_empty() {
        serde_json::Value::Object(Default::default())
    } else {
        serde_json::from_str(json)
            .map_err(|e| Status::invalid_argument(format!("env_config_json is not JSON: {e}")))?
    };
    let obj = value.as_object_mut().ok_or_else(|| {
        Status::invalid_argument("env_config_json must be a JSON object".to_string())
    })?;
    let name = serde_json::Value::String(preset.name().to_string());
    match obj.get("randomization") {
        Some(given) if *given != name => {
            return Err(Status::invalid_argument(format!(
                "setting `randomization` = {name} conflicts with env_config_json's randomization {given}"
            )))
        }
        _ => {}
    }
    obj.insert("randomization".into(), name);
    Ok(value.to_string())
}

/// The product of a tensor's shape, resolving one negative dimension from `len` elements.
fn resolve_shape(shape: &[i32], len: usize) -> Result<Vec<i64>, String> {
    let negatives = shape.iter().filter(|&&d| d < 0).count();
    if negatives > 1 {
        return Err(format!(
            "shape {shape:?} has more than one variable dimension"
        ));
    }
    let known: i64 = shape
        .iter()
        .filter(|&&d| d >= 0)
        .map(|&d| d as i64)
        .product();
    shape
        .iter()
        .map(|&d| {
            if d >= 0 {
                Ok(d as i64)
            } else if known > 0 && len as i64 % known == 0 {
                Ok(len as i64 / known)
            } else {
                Err(format!(
                    "shape {shape:?}: {len} elements do not fill the variable dimension"
                ))
            }
        })
        .collect()
}

/// The action tensor's values, checked against the spec (dtype, shape, broadcast, bounds).
fn action_values(world: &World, t: &dm::Tensor) -> Result<Vec<f32>, Status> {
    let bad = |m: String| Status::invalid_argument(format!("action (uid {ACTION_UID}): {m}"));
    let values = match &t.payload {
        Some(dm::tensor::Payload::Floats(a)) => &a.array,
        _ => {
            return Err(bad(format!(
                "must be float32 (Tensor.floats), got {}",
                payload_kind(t)
            )))
        }
    };
    let spec_shape = &world.specs.actions[&ACTION_UID].shape;
    let expected = world.count * ACT_DIM;
    let shape = resolve_shape(&t.shape, values.len()).map_err(bad)?;
    let wanted: Vec<i64> = spec_shape.iter().map(|&d| d as i64).collect();
    if shape != wanted {
        return Err(bad(format!(
            "shape {:?} (resolved {shape:?}) does not match the spec's {spec_shape:?}",
            t.shape
        )));
    }
    let values = if values.len() == expected {
        values.clone()
    } else if values.len() == 1 {
        vec![values[0]; expected]
    } else {
        return Err(bad(format!(
            "shape {spec_shape:?} needs {expected} values (or one, broadcast), got {}",
            values.len()
        )));
    };
    if world.bounded {
        // Non-finite values are left to the simulator, which names the instance and component.
        if let Some((i, v)) = values
            .iter()
            .enumerate()
            .find(|(_, v)| v.is_finite() && !(-1.0..=1.0).contains(*v))
        {
            return Err(bad(format!(
                "value {v} at flat index {i} is outside the spec's bounds [-1, 1]"
            )));
        }
    }
    Ok(values)
}

fn float_tensor(array: Vec<f32>, shape: Vec<i32>) -> dm::Tensor {
    dm::Tensor {
        payload: Some(dm::tensor::Payload::Floats(dm::tensor::FloatArray {
            array,
        })),
        shape,
    }
}

fn check_requested(uids: &[u64]) -> Result<(), Status> {
    match uids
        .iter()
        .find(|u| **u != OBSERVATION_UID && **u != REWARD_UID)
    {
        Some(u) => Err(Status::invalid_argument(format!(
            "unknown observation uid {u} (known: {OBSERVATION_UID} observation, {REWARD_UID} reward)"
        ))),
        None => Ok(()),
    }
}

fn observations(
    uids: &[u64],
    count: usize,
    obs: &[f32],
    rewards: Vec<f32>,
) -> HashMap<u64, dm::Tensor> {
    let mut out = HashMap::new();
    if uids.contains(&OBSERVATION_UID) {
        out.insert(
            OBSERVATION_UID,
            float_tensor(obs.to_vec(), with_dim(lead(count), OBS_DIM)),
        );
    }
    if uids.contains(&REWARD_UID) {
        out.insert(REWARD_UID, float_tensor(rewards, lead(count)));
    }
    out
}

/// The one state of all instances from per-instance end flags (they agree: see the module doc).
fn shared_flag(flags: &[u8], what: &str) -> Result<bool, Status> {
    let ended = flags.iter().filter(|&&f| f != 0).count();
    if ended != 0 && ended != flags.len() {
        let message = format!("{ended} of {} instances {what} alone", flags.len());
        tracing::error!("internal error: {message}");
        return Err(Status::internal(message));
    }
    Ok(ended != 0)
}

fn not_joined() -> Status {
    Status::failed_precondition("this connection has not joined a world (send JoinWorld first)")
}

fn destroyed(name: &str) -> Status {
    Status::not_found(format!("world `{name}` was destroyed"))
}

type Answer = dm::environment_response::Payload;

impl DmEnvService {
    /// The protocol over `sim`'s batches and limits.
    pub fn new(sim: SimService) -> DmEnvService {
        DmEnvService {
            inner: Arc::new(Inner {
                sim,
                worlds: StdMutex::new(HashMap::new()),
                next_world: AtomicU64::new(1),
                next_connection: AtomicU64::new(1),
                shutdown: watch::Sender::new(false),
            }),
        }
    }

    /// Ends open streams (destroying their worlds). Call it when the server begins a graceful
    /// shutdown, so long-lived streams do not hold it open.
    pub fn begin_shutdown(&self) {
        self.inner.shutdown.send_replace(true);
    }

    fn sim(&self) -> &SimService {
        &self.inner.sim
    }

    fn world(&self, name: &str) -> Result<Arc<World>, Status> {
        registry(&self.inner).get(name).cloned().ok_or_else(|| {
            Status::not_found(format!(
                "no world `{name}` (never created, destroyed, or its creating stream ended)"
            ))
        })
    }

    async fn create_batch(&self, count: u32, seed: u64, json: &str) -> Result<u64, Status> {
        let req = pb::CreateBatchRequest {
            count,
            seed,
            env_config_json: json.to_string(),
        };
        Ok(Simulator::create_batch(self.sim(), Request::new(req))
            .await?
            .into_inner()
            .batch_id)
    }

    async fn close_batch(&self, batch_id: u64) {
        // NOT_FOUND only if a sim client closed it by id: nothing left to free then.
        let _ =
            Simulator::close_batch(self.sim(), Request::new(pb::CloseBatchRequest { batch_id }))
                .await;
    }

    async fn create_world(
        &self,
        conn: &mut Connection,
        req: dm::CreateWorldRequest,
    ) -> Result<Answer, Status> {
        let (mut seed, mut count, mut json, mut preset) = (0u64, 1u64, String::new(), None);
        for (name, t) in sorted(&req.settings) {
            match name.as_str() {
                "seed" => seed = setting_u64(name, t)?,
                "count" => count = setting_u64(name, t)?,
                "env_config_json" => json = setting_string(name, t)?,
                "randomization" => preset = Some(setting_string(name, t)?),
                other => {
                    return Err(Status::invalid_argument(format!(
                        "unknown world setting `{other}` (known: {CREATE_SETTINGS})"
                    )))
                }
            }
        }
        if let Some(p) = preset {
            json = merge_randomization(&json, &p)?;
        }
        let count = u32::try_from(count).map_err(|_| {
            Status::resource_exhausted(format!("count {count} exceeds this server's limit"))
        })?;
        // The simulator validates count, config and limits; what it accepts parses again here.
        let batch_id = self.create_batch(count, seed, &json).await?;
        let config = match EnvConfig::from_json(&json) {
            Ok(c) => c,
            Err(e) => {
                self.close_batch(batch_id).await;
                return Err(Status::internal(format!(
                    "accepted config does not parse: {e}"
                )));
            }
        };
        let count = count as usize;
        let n = self.inner.next_world.fetch_add(1, Ordering::Relaxed);
        let name = format!("world-{n}");
        let world = Arc::new(World {
            name: name.clone(),
            count,
            env_config_json: json,
            bounded: config.saturate_actions,
            specs: world_specs(count, config.saturate_actions),
            state: Mutex::new(WorldState {
                batch_id,
                joined: None,
                running: false,
                interrupt_pending: false,
                last_observations: vec![0.0; count * OBS_DIM],
                destroyed: false,
            }),
        });
        registry(&self.inner).insert(name.clone(), world);
        conn.created.insert(name.clone());
        tracing::debug!(world = %name, count, seed, batch_id, "dm_env_rpc world created");
        Ok(Answer::CreateWorld(dm::CreateWorldResponse {
            world_name: name,
        }))
    }

    async fn join_world(
        &self,
        conn: &mut Connection,
        req: dm::JoinWorldRequest,
    ) -> Result<Answer, Status> {
        if let Some(w) = &conn.joined {
            return Err(Status::failed_precondition(format!(
                "this connection is already joined to world `{}` (LeaveWorld first; one world per connection)",
                w.name
            )));
        }
        no_settings("join", &req.settings)?;
        let world = self.world(&req.world_name)?;
        {
            let mut s = world.state.lock().await;
            if s.destroyed {
                return Err(destroyed(&world.name));
            }
            if s.joined.is_some() {
                return Err(Status::failed_precondition(format!(
                    "world `{}` already has its agent (one join per world)",
                    world.name
                )));
            }
            s.joined = Some(conn.id);
            s.running = false;
            s.interrupt_pending = false;
        }
        let specs = world.specs.clone();
        conn.joined = Some(world);
        Ok(Answer::JoinWorld(dm::JoinWorldResponse {
            specs: Some(specs),
        }))
    }

    async fn step(&self, conn: &mut Connection, req: dm::StepRequest) -> Result<Answer, Status> {
        let world = conn.joined.clone().ok_or_else(not_joined)?;
        check_requested(&req.requested_observations)?;
        if let Some(uid) = req.actions.keys().find(|&&u| u != ACTION_UID) {
            return Err(Status::invalid_argument(format!(
                "unknown action uid {uid} (known: {ACTION_UID} action)"
            )));
        }
        let mut s = world.state.lock().await;
        if s.destroyed {
            drop(s);
            conn.joined = None;
            return Err(destroyed(&world.name));
        }
        let uids = &req.requested_observations;
        if s.interrupt_pending {
            // Another connection reset the world mid-sequence: this step ends it.
            s.interrupt_pending = false;
            s.running = false;
            let obs = observations(
                uids,
                world.count,
                &s.last_observations,
                vec![0.0; world.count],
            );
            return Ok(Answer::Step(dm::StepResponse {
                state: dm::EnvironmentStateType::Interrupted as i32,
                observations: obs,
            }));
        }
        let batch_id = s.batch_id;
        let (reply, state) = if !s.running {
            // A new sequence: the actions are ignored (the protocol's rule).
            let r = Simulator::reset(self.sim(), Request::new(pb::ResetRequest { batch_id }))
                .await?
                .into_inner();
            (r, dm::EnvironmentStateType::Running)
        } else {
            let t = req.actions.get(&ACTION_UID).ok_or_else(|| {
                Status::invalid_argument(format!(
                    "the action (uid {ACTION_UID}) is required in a running sequence"
                ))
            })?;
            let actions = action_values(&world, t)?;
            let r = Simulator::step(
                self.sim(),
                Request::new(pb::StepRequest { batch_id, actions }),
            )
            .await?
            .into_inner();
            let state = if shared_flag(&r.terminated, "terminated")? {
                dm::EnvironmentStateType::Terminated
            } else if shared_flag(&r.truncated, "reached the time limit")? {
                dm::EnvironmentStateType::Interrupted
            } else {
                dm::EnvironmentStateType::Running
            };
            (r, state)
        };
        s.running = state == dm::EnvironmentStateType::Running;
        let obs = observations(uids, world.count, &reply.observations, reply.rewards);
        s.last_observations = reply.observations;
        Ok(Answer::Step(dm::StepResponse {
            state: state as i32,
            observations: obs,
        }))
    }

    async fn reset(&self, conn: &mut Connection, req: dm::ResetRequest) -> Result<Answer, Status> {
        let world = conn.joined.clone().ok_or_else(not_joined)?;
        no_settings("reset", &req.settings)?;
        let mut s = world.state.lock().await;
        if s.destroyed {
            drop(s);
            conn.joined = None;
            return Err(destroyed(&world.name));
        }
        s.running = false;
        s.interrupt_pending = false;
        Ok(Answer::Reset(dm::ResetResponse {
            specs: Some(world.specs.clone()),
        }))
    }

    async fn reset_world(
        &self,
        conn: &mut Connection,
        req: dm::ResetWorldRequest,
    ) -> Result<Answer, Status> {
        let world = self.world(&req.world_name)?;
        let mut seed = None;
        for (name, t) in sorted(&req.settings) {
            match name.as_str() {
                "seed" => seed = Some(setting_u64(name, t)?),
                other => {
                    return Err(Status::invalid_argument(format!(
                        "unknown reset_world setting `{other}` (known: seed)"
                    )))
                }
            }
        }
        let mut s = world.state.lock().await;
        if s.destroyed {
            return Err(destroyed(&world.name));
        }
        if let Some(seed) = seed {
            // The new batch first: if it cannot be made, the world is unchanged.
            let id = self
                .create_batch(world.count as u32, seed, &world.env_config_json)
                .await?;
            let old = std::mem::replace(&mut s.batch_id, id);
            self.close_batch(old).await;
        }
        if s.joined == Some(conn.id) {
            s.running = false;
            s.interrupt_pending = false;
        } else if s.running {
            s.interrupt_pending = true;
        }
        Ok(Answer::ResetWorld(dm::ResetWorldResponse {}))
    }

    async fn leave_world(&self, conn: &mut Connection) -> Result<Answer, Status> {
        if let Some(world) = conn.joined.take() {
            leave(&world, conn.id).await;
        }
        Ok(Answer::LeaveWorld(dm::LeaveWorldResponse {}))
    }

    async fn destroy_world(
        &self,
        conn: &mut Connection,
        req: dm::DestroyWorldRequest,
    ) -> Result<Answer, Status> {
        if conn
            .joined
            .as_ref()
            .is_some_and(|w| w.name == req.world_name)
        {
            return Err(Status::failed_precondition(format!(
                "this connection is joined to world `{}`: LeaveWorld before DestroyWorld",
                req.world_name
            )));
        }
        self.world(&req.world_name)?;
        self.destroy(&req.world_name).await;
        conn.created.remove(&req.world_name);
        Ok(Answer::DestroyWorld(dm::DestroyWorldResponse {}))
    }

    /// Removes a world (if still there) and closes its batch.
    async fn destroy(&self, name: &str) {
        let Some(world) = registry(&self.inner).remove(name) else {
            return;
        };
        let mut s = world.state.lock().await;
        s.destroyed = true;
        self.close_batch(s.batch_id).await;
        tracing::debug!(world = %name, "dm_env_rpc world destroyed");
    }

    /// Answers one request; errors become `EnvironmentResponse.error`.
    async fn request(
        &self,
        conn: &mut Connection,
        req: dm::EnvironmentRequest,
    ) -> dm::EnvironmentResponse {
        use dm::environment_request::Payload as Q;
        let result = match req.payload {
            Some(Q::CreateWorld(r)) => self.create_world(conn, r).await,
            Some(Q::JoinWorld(r)) => self.join_world(conn, r).await,
            Some(Q::Step(r)) => self.step(conn, r).await,
            Some(Q::Reset(r)) => self.reset(conn, r).await,
            Some(Q::ResetWorld(r)) => self.reset_world(conn, r).await,
            Some(Q::LeaveWorld(_)) => self.leave_world(conn).await,
            Some(Q::DestroyWorld(r)) => self.destroy_world(conn, r).await,
            Some(Q::Extension(any)) => Err(Status::unimplemented(format!(
                "extension requests are not supported (got `{}`)",
                any.type_url
            ))),
            None => Err(Status::invalid_argument(
                "EnvironmentRequest has no payload set",
            )),
        };
        dm::EnvironmentResponse {
            payload: Some(result.unwrap_or_else(|s| {
                Answer::Error(RpcStatus {
                    code: s.code() as i32,
                    message: s.message().to_string(),
                    details: vec![],
                })
            })),
        }
    }

    /// Serves one stream until the client ends it, drops it, or the server shuts down.
    async fn run(
        self,
        mut inbound: Streaming<dm::EnvironmentRequest>,
        tx: mpsc::Sender<Result<dm::EnvironmentResponse, Status>>,
    ) {
        let mut shutdown = self.inner.shutdown.subscribe();
        let mut conn = Connection {
            service: self.clone(),
            id: self.inner.next_connection.fetch_add(1, Ordering::Relaxed),
            joined: None,
            created: HashSet::new(),
        };
        loop {
            let next = tokio::select! {
                m = inbound.message() => m,
                _ = shutdown.wait_for(|s| *s) => break,
            };
            let req = match next {
                Ok(Some(req)) => req,
                Ok(None) => break,
                Err(status) => {
                    tracing::debug!("dm_env_rpc stream ended: {status}");
                    break;
                }
            };
            let resp = self.request(&mut conn, req).await;
            tokio::select! {
                sent = tx.send(Ok(resp)) => if sent.is_err() { break },
                _ = shutdown.wait_for(|s| *s) => break,
            }
        }
    }
}

type ProcessStream = Pin<Box<dyn Stream<Item = Result<dm::EnvironmentResponse, Status>> + Send>>;

#[tonic::async_trait]
impl Environment for DmEnvService {
    type ProcessStream = ProcessStream;

    async fn process(
        &self,
        request: Request<Streaming<dm::EnvironmentRequest>>,
    ) -> Result<Response<Self::ProcessStream>, Status> {
        let (tx, rx) = mpsc::channel(STREAM_BUFFER);
        tokio::spawn(self.clone().run(request.into_inner(), tx));
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ints(v: Vec<i64>, shape: Vec<i32>) -> dm::Tensor {
        dm::Tensor {
            payload: Some(dm::tensor::Payload::Int64s(dm::tensor::Int64Array {
                array: v,
            })),
            shape,
        }
    }

    #[test]
    fn integer_settings_take_any_integer_scalar_and_reject_the_rest() {
        assert_eq!(setting_u64("seed", &ints(vec![7], vec![])).unwrap(), 7);
        let u = dm::Tensor {
            payload: Some(dm::tensor::Payload::Uint64s(dm::tensor::Uint64Array {
                array: vec![u64::MAX],
            })),
            shape: vec![],
        };
        assert_eq!(setting_u64("seed", &u).unwrap(), u64::MAX);
        for bad in [ints(vec![-1], vec![]), ints(vec![1, 2], vec![2])] {
            let e = setting_u64("seed", &bad).unwrap_err();
            assert_eq!(e.code(), tonic::Code::InvalidArgument);
            assert!(e.message().contains("`seed`"), "{}", e.message());
        }
        let f = float_tensor(vec![1.0], vec![]);
        assert!(setting_u64("count", &f)
            .unwrap_err()
            .message()
            .contains("floats"));
    }

    #[test]
    fn randomization_merges_into_the_config_and_conflicts_are_errors() {
        let j = merge_randomization("", "report").unwrap();
        assert_eq!(
            EnvConfig::from_json(&j).unwrap().randomization,
            Randomization::Report
        );
        let j = merge_randomization(r#"{"episode_steps": 5}"#, "original-code").unwrap();
        let c = EnvConfig::from_json(&j).unwrap();
        assert_eq!(
            (c.episode_steps, c.randomization),
            (5, Randomization::OriginalCode)
        );
        assert!(merge_randomization(r#"{"randomization": "none"}"#, "report").is_err());
        assert!(merge_randomization(r#"{"randomization": "report"}"#, "report").is_ok());
        assert!(merge_randomization("", "bogus")
            .unwrap_err()
            .message()
            .contains("bogus"));
    }

    #[test]
    fn shapes_resolve_one_variable_dimension() {
        assert_eq!(resolve_shape(&[2], 2).unwrap(), vec![2]);
        assert_eq!(resolve_shape(&[-1, 2], 6).unwrap(), vec![3, 2]);
        assert!(resolve_shape(&[-1, 2], 5).is_err());
        assert!(resolve_shape(&[-1, -1], 4).is_err());
        assert_eq!(resolve_shape(&[], 1).unwrap(), Vec::<i64>::new());
    }
}
