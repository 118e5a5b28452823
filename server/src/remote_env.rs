//! [`RemoteEnv`]: an [`EnvSource`] over one or more `gyro-server sim` servers, with failover.
//!
//! # Sharding
//! The N instances are cut into `min(N, servers)` contiguous shards (sizes differing by at most
//! one); shard `j` starts as a batch on server `j` (or on a healthy server if that one is down at
//! connect time). Every call sends each shard's slice concurrently and concatenates the replies in
//! instance order, so the trainer sees one dense N-instance batch.
//!
//! # Determinism
//! A batch instance's episodes depend only on `(batch seed, index in the batch)` (see
//! `gyro_sim::batch`). Shard 0 is created with the run seed itself and shard `j > 0` with
//! `instance_seed(seed, j)`, so:
//! - with one server (one shard) a `RemoteEnv` is bit-identical to a `LocalEnv` with the same seed;
//! - with several servers, instances `0..len(shard 0)` match the `LocalEnv`, the others draw other
//!   (but fixed) episodes; two `RemoteEnv`s with the same urls count, N and seed are identical
//!   as long as no server fails.
//!
//! # Failover
//! A transport failure (or any status other than a client error) on a server marks it down; the
//! shard it held is re-homed on a healthy server in the same call: a fresh batch is created there
//! with the seed `instance_seed(shard seed, 0x5EED_0000 + k)` for its `k`-th re-home and reset,
//! and that call returns the shard's new first observations with `first = 1`, reward 0 and both
//! end flags 0 — the autoreset contract's "action ignored" step, so the replay stores no
//! transition. Down servers are reconnected with exponential backoff (from
//! [`RemoteEnvOptions::backoff_initial`] to [`RemoteEnvOptions::backoff_max`]) at later calls and
//! become re-home targets again; shards are not moved back. If no server is healthy, a call keeps
//! retrying until [`RemoteEnvOptions::max_wait`] has passed and then fails with an error saying so.
//! [`RemoteEnv::status`] reports which servers are up and where every shard lives; a handle from
//! [`RemoteEnv::observe`] receives that status at every change (a server lost or reconnected, a
//! shard placed, a wait for a healthy server begun), so others can show it while the env is busy.
//!
//! The synchronous [`EnvSource`] methods drive the gRPC calls on a current-thread tokio runtime
//! the struct owns, so a `RemoteEnv` must not be used from inside an async context.

use std::fmt;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use gyro_learner::env::EnvSource;
use gyro_learner::error::{LearnerError, Result};
use gyro_proto::sim::v1 as pb;
use gyro_proto::sim::v1::simulator_client::SimulatorClient;
use gyro_sim::batch::instance_seed;
use gyro_sim::{EnvConfig, StepBuffers, ACT_DIM, OBS_DIM};
use tonic::transport::{Channel, Endpoint};
use tonic::Code;

type Client = SimulatorClient<Channel>;

/// Timeouts and retry policy of a [`RemoteEnv`].
#[derive(Clone, Debug)]
pub struct RemoteEnvOptions {
    /// Longest a call waits for a healthy server when none is up, before it fails.
    pub max_wait: Duration,
    /// Timeout of one connection attempt.
    pub connect_timeout: Duration,
    /// Timeout of one RPC.
    pub rpc_timeout: Duration,
    /// First delay before reconnecting a server that failed; doubled on every failed attempt.
    pub backoff_initial: Duration,
    /// Largest reconnection delay.
    pub backoff_max: Duration,
}

impl Default for RemoteEnvOptions {
    fn default() -> Self {
        RemoteEnvOptions {
            max_wait: Duration::from_secs(30),
            connect_timeout: Duration::from_secs(2),
            rpc_timeout: Duration::from_secs(30),
            backoff_initial: Duration::from_millis(100),
            backoff_max: Duration::from_secs(10),
        }
    }
}

struct Server {
    url: String,
    client: Option<Client>,
    /// Consecutive failures (0 while up).
    failures: u32,
    next_retry: Instant,
    backoff: Duration,
}

impl Server {
    fn is_up(&self) -> bool {
        self.client.is_some()
    }
}

struct Shard {
    start: usize,
    len: usize,
    seed: u64,
    rehomes: u64,
    /// The server and batch holding the shard; `None` when it must be (re-)created.
    home: Option<(usize, u64)>,
}

/// How a server in a [`RemoteEnvStatus`] stands.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SimState {
    /// Connected; its shards step there.
    Connected,
    /// Lost recently; reconnection is retried with a growing backoff (below the maximum).
    Reconnecting,
    /// Away for a while: retried only every `backoff_max` (or never reached yet after that long).
    Down,
}

/// A status handle [`RemoteEnv::observe`] keeps up to date.
pub type StatusHandle = Arc<Mutex<Option<RemoteEnvStatus>>>;

/// One server in a [`RemoteEnvStatus`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ServerStatus {
    pub url: String,
    pub up: bool,
    pub state: SimState,
    /// Consecutive failed attempts (0 while up).
    pub failures: u32,
    /// Shards this server holds.
    pub shards: Vec<usize>,
}

/// Where a [`RemoteEnv`] stands: servers up or down and the home of every shard.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RemoteEnvStatus {
    pub servers: Vec<ServerStatus>,
    /// Shard `j`'s instance range.
    pub shard_ranges: Vec<(usize, usize)>,
    /// Times shards were re-homed after a failure, over all shards.
    pub rehomes: u64,
    /// A call is waiting for a healthy server (none is up); it fails after `max_wait`.
    pub waiting: bool,
}

impl fmt::Display for RemoteEnvStatus {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let up = self.servers.iter().filter(|s| s.up).count();
        write!(
            f,
            "{up}/{} sim servers up, {} re-homes",
            self.servers.len(),
            self.rehomes
        )?;
        for s in &self.servers {
            write!(
                f,
                "; {} {} shards {:?}",
                s.url,
                if s.up { "up" } else { "down" },
                s.shards
            )?;
        }
        Ok(())
    }
}

/// What went wrong with one RPC.
enum Failure {
    /// The server is unreachable or broken: mark it down and re-home.
    Server(String),
    /// The server is fine but lost the batch (e.g. restarted): re-home, keep the server.
    Batch(String),
    /// The request itself is wrong: no failover, the call fails.
    Fatal(String),
}

fn classify(status: &tonic::Status) -> Failure {
    let msg = format!("{}: {}", status.code(), status.message());
    match status.code() {
        Code::InvalidArgument
        | Code::FailedPrecondition
        | Code::OutOfRange
        | Code::Unimplemented
        | Code::PermissionDenied
        | Code::Unauthenticated => Failure::Fatal(msg),
        Code::NotFound | Code::ResourceExhausted => Failure::Batch(msg),
        _ => Failure::Server(msg),
    }
}

fn invalid(msg: String) -> LearnerError {
    LearnerError::Invalid(msg)
}

/// An [`EnvSource`] whose instances live on remote simulator servers (see the module docs).
pub struct RemoteEnv {
    rt: tokio::runtime::Runtime,
    servers: Vec<Server>,
    shards: Vec<Shard>,
    config: EnvConfig,
    config_json: String,
    n: usize,
    buffers: StepBuffers,
    options: RemoteEnvOptions,
    waiting: bool,
    observer: Option<StatusHandle>,
}

impl RemoteEnv {
    /// N instances over the servers at `urls` (e.g. `http://127.0.0.1:50051`), seeded with
    /// `seed`, with the default [`RemoteEnvOptions`].
    pub fn connect(urls: &[String], config: EnvConfig, n: usize, seed: u64) -> Result<RemoteEnv> {
        RemoteEnv::connect_with(urls, config, n, seed, RemoteEnvOptions::default())
    }

    /// [`RemoteEnv::connect`] with explicit timeouts and retry policy.
    pub fn connect_with(
        urls: &[String],
        config: EnvConfig,
        n: usize,
        seed: u64,
        options: RemoteEnvOptions,
    ) -> Result<RemoteEnv> {
        if urls.is_empty() {
            return Err(invalid("remote environment: no sim server given".into()));
        }
        if n == 0 {
            return Err(invalid("remote environment: 0 instances".into()));
        }
        let config_json = serde_json::to_string(&config)
            .map_err(|e| invalid(format!("remote environment: cannot encode config: {e}")))?;
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| invalid(format!("remote environment: cannot start a runtime: {e}")))?;
        let now = Instant::now();
        let servers = urls
            .iter()
            .map(|u| Server {
                url: u.clone(),
                client: None,
                failures: 0,
                next_retry: now,
                backoff: options.backoff_initial,
            })
            .collect();
        let k = urls.len().min(n);
        let shards = (0..k)
            .map(|j| {
                let start = j * n / k;
                let end = (j + 1) * n / k;
                Shard {
                    start,
                    len: end - start,
                    seed: if j == 0 {
                        seed
                    } else {
                        instance_seed(seed, j as u64)
                    },
                    rehomes: 0,
                    home: None,
                }
            })
            .collect();
        let mut env = RemoteEnv {
            rt,
            servers,
            shards,
            config,
            config_json,
            n,
            buffers: StepBuffers {
                observations: vec![0.0; n * OBS_DIM],
                rewards: vec![0.0; n],
                terminated: vec![0; n],
                truncated: vec![0; n],
                first: vec![0; n],
            },
            options,
            waiting: false,
            observer: None,
        };
        env.reconnect_due();
        // Place every shard: on its own server when that is up, else on any healthy one.
        let deadline = Instant::now() + env.options.max_wait;
        for j in 0..env.shards.len() {
            let preferred = j;
            env.place(j, Some(preferred), false, deadline)?;
        }
        tracing::info!(status = %env.status(), "remote environment connected");
        Ok(env)
    }

    /// Servers up or down and the home of every shard.
    pub fn status(&self) -> RemoteEnvStatus {
        RemoteEnvStatus {
            servers: self
                .servers
                .iter()
                .enumerate()
                .map(|(i, s)| ServerStatus {
                    url: s.url.clone(),
                    up: s.is_up(),
                    state: if s.is_up() {
                        SimState::Connected
                    } else if s.backoff < self.options.backoff_max {
                        SimState::Reconnecting
                    } else {
                        SimState::Down
                    },
                    failures: s.failures,
                    shards: (0..self.shards.len())
                        .filter(|&j| matches!(self.shards[j].home, Some((h, _)) if h == i))
                        .collect(),
                })
                .collect(),
            shard_ranges: self
                .shards
                .iter()
                .map(|s| (s.start, s.start + s.len))
                .collect(),
            rehomes: self.shards.iter().map(|s| s.rehomes).sum(),
            waiting: self.waiting,
        }
    }

    /// Keeps `handle` up to date with [`RemoteEnv::status`] from now on (written at once and at
    /// every change).
    pub fn observe(&mut self, handle: StatusHandle) {
        self.observer = Some(handle);
        self.publish();
    }

    fn publish(&self) {
        if let Some(h) = &self.observer {
            let status = self.status();
            let mut slot = h.lock().unwrap_or_else(|e| e.into_inner());
            if slot.as_ref() != Some(&status) {
                *slot = Some(status);
            }
        }
    }

    fn mark_down(&mut self, i: usize, why: &str) {
        let opts = &self.options;
        let s = &mut self.servers[i];
        if s.is_up() {
            tracing::warn!(server = %s.url, error = why, "sim server down");
            s.backoff = opts.backoff_initial;
        } else {
            s.backoff = (s.backoff * 2).min(opts.backoff_max);
        }
        s.client = None;
        s.failures += 1;
        s.next_retry = Instant::now() + s.backoff;
        for shard in &mut self.shards {
            if matches!(shard.home, Some((h, _)) if h == i) {
                shard.home = None;
            }
        }
        self.publish();
    }

    /// Tries to reconnect every down server whose backoff has elapsed.
    fn reconnect_due(&mut self) {
        let now = Instant::now();
        let due: Vec<usize> = (0..self.servers.len())
            .filter(|&i| !self.servers[i].is_up() && self.servers[i].next_retry <= now)
            .collect();
        if due.is_empty() {
            return;
        }
        let (connect_timeout, rpc_timeout) =
            (self.options.connect_timeout, self.options.rpc_timeout);
        let attempts: Vec<(usize, String)> = due
            .iter()
            .map(|&i| (i, self.servers[i].url.clone()))
            .collect();
        let results = self.rt.block_on(async move {
            let mut set = tokio::task::JoinSet::new();
            for (i, url) in attempts {
                set.spawn(async move {
                    let r = async {
                        let ep = Endpoint::from_shared(url)
                            .map_err(|e| e.to_string())?
                            .connect_timeout(connect_timeout)
                            .timeout(rpc_timeout);
                        let ch = ep.connect().await.map_err(|e| e.to_string())?;
                        Ok::<_, String>(
                            SimulatorClient::new(ch)
                                .max_decoding_message_size(64 << 20)
                                .max_encoding_message_size(64 << 20),
                        )
                    }
                    .await;
                    (i, r)
                });
            }
            set.join_all().await
        });
        for (i, r) in results {
            match r {
                Ok(client) => {
                    let s = &mut self.servers[i];
                    if s.failures > 0 {
                        tracing::info!(server = %s.url, "sim server reconnected");
                    }
                    s.client = Some(client);
                    s.failures = 0;
                    s.backoff = self.options.backoff_initial;
                }
                Err(e) => {
                    tracing::debug!(server = %self.servers[i].url, error = %e, "connect failed");
                    self.mark_down(i, &e);
                }
            }
        }
        self.publish();
    }

    /// Creates a batch for shard `j` on a healthy server (`preferred` first, else the one holding
    /// the fewest shards), waiting for one until `deadline`; with `reset`, also resets it and
    /// writes its first observations into the buffers (a fresh batch, like a new `BatchEnv`,
    /// starts its first episode on the caller's `reset`).
    fn place(
        &mut self,
        j: usize,
        preferred: Option<usize>,
        reset: bool,
        deadline: Instant,
    ) -> Result<()> {
        let mut skip = vec![false; self.servers.len()];
        loop {
            let load = |i: usize| {
                self.shards
                    .iter()
                    .filter(|s| matches!(s.home, Some((h, _)) if h == i))
                    .count()
            };
            let target = preferred
                .filter(|&p| p < self.servers.len() && self.servers[p].is_up() && !skip[p])
                .or_else(|| {
                    (0..self.servers.len())
                        .filter(|&i| self.servers[i].is_up() && !skip[i])
                        .min_by_key(|&i| load(i))
                });
            let Some(i) = target else {
                if !self.waiting {
                    self.waiting = true;
                    self.publish();
                }
                if Instant::now() >= deadline {
                    self.waiting = false;
                    self.publish();
                    return Err(invalid(format!(
                        "remote environment: no healthy sim server for shard {j} after waiting {:?} ({})",
                        self.options.max_wait,
                        self.status()
                    )));
                }
                // Wait for the earliest reconnection, then try again.
                let wake = self
                    .servers
                    .iter()
                    .filter(|s| !s.is_up())
                    .map(|s| s.next_retry)
                    .min()
                    .unwrap_or_else(Instant::now)
                    .min(deadline);
                std::thread::sleep(wake.saturating_duration_since(Instant::now()));
                skip.iter_mut().for_each(|s| *s = false);
                self.reconnect_due();
                continue;
            };
            let shard = &self.shards[j];
            let seed = if shard.rehomes == 0 {
                shard.seed
            } else {
                instance_seed(shard.seed, 0x5EED_0000 + shard.rehomes)
            };
            let (count, json) = (shard.len as u32, self.config_json.clone());
            let mut client = self.servers[i].client.clone().expect("server is up");
            let r = self.rt.block_on(async move {
                let created = client
                    .create_batch(pb::CreateBatchRequest {
                        count,
                        seed,
                        env_config_json: json,
                    })
                    .await?
                    .into_inner();
                let id = created.batch_id;
                if !reset {
                    return Ok::<_, tonic::Status>((id, None));
                }
                let out = client
                    .reset(pb::ResetRequest { batch_id: id })
                    .await?
                    .into_inner();
                Ok((id, Some(out)))
            });
            match r {
                Ok((id, out)) => {
                    if let Some(out) = out {
                        self.write(j, &out)?;
                    }
                    self.shards[j].home = Some((i, id));
                    self.waiting = false;
                    self.publish();
                    return Ok(());
                }
                Err(status) => match classify(&status) {
                    Failure::Fatal(m) => {
                        return Err(invalid(format!(
                            "remote environment: {} refused shard {j}: {m}",
                            self.servers[i].url
                        )))
                    }
                    Failure::Batch(m) => {
                        tracing::warn!(server = %self.servers[i].url, error = %m, "cannot host shard {j}");
                        skip[i] = true;
                    }
                    Failure::Server(m) => self.mark_down(i, &m),
                },
            }
        }
    }

    /// Copies one shard's reply into the dense buffers, checking its shape.
    fn write(&mut self, j: usize, out: &pb::StepResponse) -> Result<()> {
        let (a, len) = (self.shards[j].start, self.shards[j].len);
        if out.observations.len() != len * OBS_DIM
            || out.rewards.len() != len
            || out.terminated.len() != len
            || out.truncated.len() != len
            || out.first.len() != len
        {
            return Err(invalid(format!(
                "remote environment: shard {j} reply has the wrong shape for {len} instances"
            )));
        }
        let b = &mut self.buffers;
        b.observations[a * OBS_DIM..(a + len) * OBS_DIM].copy_from_slice(&out.observations);
        b.rewards[a..a + len].copy_from_slice(&out.rewards);
        b.terminated[a..a + len].copy_from_slice(&out.terminated);
        b.truncated[a..a + len].copy_from_slice(&out.truncated);
        b.first[a..a + len].copy_from_slice(&out.first);
        Ok(())
    }

    /// Sends one request per placed shard concurrently (`actions` = None: Reset), writes the
    /// replies, and re-homes the shards that failed or had no home.
    fn call(&mut self, actions: Option<&[f32]>) -> Result<&StepBuffers> {
        self.reconnect_due();
        let mut jobs = vec![];
        for (j, shard) in self.shards.iter().enumerate() {
            if let Some((i, id)) = shard.home {
                let client = self.servers[i].client.clone().expect("home is up");
                let acts = actions.map(|a| {
                    a[shard.start * ACT_DIM..(shard.start + shard.len) * ACT_DIM].to_vec()
                });
                jobs.push((j, i, id, client, acts));
            }
        }
        let results = self.rt.block_on(async move {
            let mut set = tokio::task::JoinSet::new();
            for (j, i, id, mut client, acts) in jobs {
                set.spawn(async move {
                    let r = match acts {
                        Some(actions) => {
                            client
                                .step(pb::StepRequest {
                                    batch_id: id,
                                    actions,
                                })
                                .await
                        }
                        None => client.reset(pb::ResetRequest { batch_id: id }).await,
                    };
                    (j, i, r.map(|r| r.into_inner()))
                });
            }
            set.join_all().await
        });
        let mut fatal = None;
        for (j, i, r) in results {
            match r {
                Ok(out) => self.write(j, &out)?,
                Err(status) => match classify(&status) {
                    Failure::Fatal(m) => {
                        fatal = Some(format!("{}: {m}", self.servers[i].url));
                    }
                    Failure::Batch(m) => {
                        tracing::warn!(server = %self.servers[i].url, error = %m, "shard {j} lost its batch");
                        self.shards[j].home = None;
                    }
                    Failure::Server(m) => self.mark_down(i, &m),
                },
            }
        }
        if let Some(m) = fatal {
            return Err(invalid(format!("remote environment: {m}")));
        }
        let deadline = Instant::now() + self.options.max_wait;
        for j in 0..self.shards.len() {
            if self.shards[j].home.is_none() {
                self.shards[j].rehomes += 1;
                self.place(j, None, true, deadline)?;
                tracing::warn!(
                    shard = j,
                    status = %self.status(),
                    "re-homed shard: its instances start new episodes (first = 1)"
                );
            }
        }
        Ok(&self.buffers)
    }
}

impl EnvSource for RemoteEnv {
    fn len(&self) -> usize {
        self.n
    }

    fn config(&self) -> &EnvConfig {
        &self.config
    }

    fn reset(&mut self) -> Result<&StepBuffers> {
        self.call(None)
    }

    fn step(&mut self, actions: &[f32]) -> Result<&StepBuffers> {
        if actions.len() != self.n * ACT_DIM {
            return Err(invalid(format!(
                "actions: expected {} values ({} instances × {ACT_DIM}), got {}",
                self.n * ACT_DIM,
                self.n,
                actions.len()
            )));
        }
        if let Some(k) = actions.iter().position(|a| !a.is_finite()) {
            return Err(invalid(format!("actions: value {k} is not finite")));
        }
        self.call(Some(actions))
    }
}

impl Drop for RemoteEnv {
    fn drop(&mut self) {
        let mut jobs = vec![];
        for shard in &self.shards {
            if let Some((i, id)) = shard.home {
                if let Some(c) = self.servers[i].client.clone() {
                    jobs.push((c, id));
                }
            }
        }
        let _ = self.rt.block_on(async move {
            let mut set = tokio::task::JoinSet::new();
            for (mut c, id) in jobs {
                set.spawn(async move {
                    let _ = tokio::time::timeout(
                        Duration::from_secs(2),
                        c.close_batch(pb::CloseBatchRequest { batch_id: id }),
                    )
                    .await;
                });
            }
            set.join_all().await
        });
    }
}
