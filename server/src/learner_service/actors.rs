//! Remote actors on the learner service: the hand-off between the RPC handlers (Act,
//! PushTransitions) and a run's thread.
//!
//! The run thread owns the algorithm and the replay buffer, as always. Each running run has one
//! bounded channel: the manager keeps its sending end (a [`RunPort`], cloned into handlers), the
//! run's trainer holds the receiving end (a [`ChannelHub`], the learner crate's
//! [`ActorHub`]). Handlers validate what they got, then send it down the channel: an action
//! request with a one-shot reply slot, or a batch of transitions. Between two updates (never
//! during one) the trainer lends the algorithm and the replay to the hub, which answers every
//! queued request with the current policy and appends every queued batch. So there is no global
//! mutable state, nothing locks the algorithm, and an Act waits at most one update (or one
//! evaluation or checkpoint, bounded by [`ACT_TIMEOUT`]). A full channel makes senders wait:
//! actors that push faster than the run learns are slowed down, not buffered without bound.
//!
//! When the run ends, its hub is dropped: queued requests get "the run ended" and later sends
//! fail the same way.

use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use gyro_learner::actors::{ActorHub, ActorMode};
use gyro_learner::algo::Algorithm;
use gyro_learner::replay::ReplayBuffer;
use gyro_learner::rng::{seeded, RunRng};
use gyro_learner::{LearnerError, TransitionColumns};
use gyro_sim::{ACT_DIM, OBS_DIM};
use serde::Serialize;
use tokio::sync::{mpsc, oneshot};

use super::error::ApiError;

/// Most observation rows one Act may carry.
pub const MAX_ACT_ROWS: usize = 16_384;
/// Most transitions one pushed batch may carry.
pub const MAX_PUSH_ROWS: usize = 65_536;
/// Messages queued for a run before senders wait.
const PORT_CAPACITY: usize = 64;
/// Longest an Act waits for the run to answer.
pub const ACT_TIMEOUT: Duration = Duration::from_secs(60);
/// Seed offset of the acting RNG (exploration noise), so acting never draws from the RNG the
/// training loop samples minibatches with.
const ACT_SEED: u64 = 0xAC70_0000;

/// What an Act returns.
#[derive(Debug, Clone, PartialEq)]
pub struct Acted {
    pub actions: Vec<f32>,
    /// Updates the policy had when it acted.
    pub version: u64,
}

enum HubMsg {
    Act {
        observations: Vec<f32>,
        explore: bool,
        reply: oneshot::Sender<Result<Acted, String>>,
    },
    Push(TransitionColumns),
}

/// Counters of a run's remote actors (shown in the run's status).
#[derive(Default, Debug)]
pub struct ActorStats {
    pub act_requests: AtomicU64,
    pub act_rows: AtomicU64,
    pub accepted: AtomicU64,
    pub rejected: AtomicU64,
    pub open_streams: AtomicI64,
    pub last_push_unix_ms: AtomicI64,
}

/// A run's actors as the APIs show them.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct ActorView {
    pub mode: &'static str,
    pub act_requests: u64,
    pub act_rows: u64,
    pub transitions_accepted: u64,
    pub transitions_rejected: u64,
    pub open_streams: u32,
    pub last_push_unix_ms: i64,
}

/// The manager's end of a running run's channel.
#[derive(Clone)]
pub struct RunPort {
    tx: mpsc::Sender<HubMsg>,
    pub mode: ActorMode,
    pub stats: Arc<ActorStats>,
}

fn ended() -> ApiError {
    ApiError::Conflict("the run ended; it takes no more requests".into())
}

fn unix_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

impl RunPort {
    /// A port and the hub its run thread serves; `seed` seeds the acting RNG.
    pub fn new(mode: ActorMode, seed: u64) -> anyhow::Result<(RunPort, ChannelHub)> {
        let (tx, rx) = mpsc::channel(PORT_CAPACITY);
        let stats = Arc::new(ActorStats::default());
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_time()
            .build()?;
        Ok((
            RunPort {
                tx,
                mode,
                stats: stats.clone(),
            },
            ChannelHub {
                rx,
                rng: seeded(seed ^ ACT_SEED),
                rt,
                stats,
            },
        ))
    }

    pub fn view(&self) -> ActorView {
        let s = &self.stats;
        ActorView {
            mode: self.mode.as_str(),
            act_requests: s.act_requests.load(Ordering::Relaxed),
            act_rows: s.act_rows.load(Ordering::Relaxed),
            transitions_accepted: s.accepted.load(Ordering::Relaxed),
            transitions_rejected: s.rejected.load(Ordering::Relaxed),
            open_streams: s.open_streams.load(Ordering::Relaxed).max(0) as u32,
            last_push_unix_ms: s.last_push_unix_ms.load(Ordering::Relaxed),
        }
    }

    /// The run's actions for `observations` (checked with [`check_observations`] first).
    pub async fn act(&self, observations: Vec<f32>, explore: bool) -> Result<Acted, ApiError> {
        let rows = check_observations(&observations).map_err(ApiError::Invalid)?;
        let (reply, answer) = oneshot::channel();
        let msg = HubMsg::Act {
            observations,
            explore,
            reply,
        };
        let wait = async {
            self.tx.send(msg).await.map_err(|_| ended())?;
            answer.await.map_err(|_| ended())
        };
        let acted = tokio::time::timeout(ACT_TIMEOUT, wait)
            .await
            .map_err(|_| {
                ApiError::Unavailable(format!(
                    "the run did not answer within {} s (busy evaluating or checkpointing); try again",
                    ACT_TIMEOUT.as_secs()
                ))
            })??
            .map_err(ApiError::internal)?;
        self.stats.act_requests.fetch_add(1, Ordering::Relaxed);
        self.stats
            .act_rows
            .fetch_add(rows as u64, Ordering::Relaxed);
        Ok(acted)
    }

    /// Hands a checked batch to the run (waits while its queue is full).
    pub async fn push(&self, batch: TransitionColumns) -> Result<(), ApiError> {
        let n = batch.len() as u64;
        self.tx
            .send(HubMsg::Push(batch))
            .await
            .map_err(|_| ended())?;
        self.stats.accepted.fetch_add(n, Ordering::Relaxed);
        self.stats
            .last_push_unix_ms
            .store(unix_ms(), Ordering::Relaxed);
        Ok(())
    }
}

/// Checks an Act's observations; returns the row count.
pub fn check_observations(observations: &[f32]) -> Result<usize, String> {
    let n = observations.len() / OBS_DIM;
    if observations.is_empty() {
        return Err("observations are required (N × 9 values, N ≥ 1)".into());
    }
    if !observations.len().is_multiple_of(OBS_DIM) {
        return Err(format!(
            "{} observation values is not a multiple of {OBS_DIM} (N × 9, row-major)",
            observations.len()
        ));
    }
    if n > MAX_ACT_ROWS {
        return Err(format!(
            "{n} observation rows exceed the limit of {MAX_ACT_ROWS} per call"
        ));
    }
    if let Some(i) = observations.iter().position(|v| !v.is_finite()) {
        return Err(format!(
            "observation row {} holds a non-finite value ({}) at column {}",
            i / OBS_DIM,
            observations[i],
            i % OBS_DIM
        ));
    }
    Ok(n)
}

/// Checks a pushed batch's columns (lengths, finite values, 0/1 flags, size) and returns them as
/// the replay's columns.
pub fn check_batch(t: TransitionColumns) -> Result<TransitionColumns, String> {
    let n = t.rewards.len();
    if n == 0 {
        return Err("an empty batch (no rewards)".into());
    }
    if n > MAX_PUSH_ROWS {
        return Err(format!(
            "{n} transitions exceed the limit of {MAX_PUSH_ROWS} per batch"
        ));
    }
    t.view().validate().map_err(|e| match e {
        LearnerError::Invalid(m) => m,
        other => other.to_string(),
    })?;
    debug_assert_eq!(t.actions.len(), n * ACT_DIM);
    Ok(t)
}

/// The run thread's end of the channel: the learner crate's [`ActorHub`].
pub struct ChannelHub {
    rx: mpsc::Receiver<HubMsg>,
    rng: RunRng,
    /// Only for waiting on the channel with a timeout from this synchronous thread.
    rt: tokio::runtime::Runtime,
    stats: Arc<ActorStats>,
}

impl ChannelHub {
    fn handle(
        &mut self,
        msg: HubMsg,
        algo: &mut dyn Algorithm,
        replay: &mut ReplayBuffer,
        updates: u64,
    ) -> usize {
        match msg {
            HubMsg::Act {
                observations,
                explore,
                reply,
            } => {
                let mut actions = vec![0.0f32; observations.len() / OBS_DIM * ACT_DIM];
                let r = algo
                    .act(&observations, &mut actions, &mut self.rng, explore)
                    .map(|()| Acted {
                        actions,
                        version: updates,
                    })
                    .map_err(|e| format!("acting failed: {e}"));
                let _ = reply.send(r);
                0
            }
            HubMsg::Push(batch) => match replay.push(batch.view()) {
                Ok(()) => batch.len(),
                Err(e) => {
                    // Checked before it was queued, so this is not expected; count and go on.
                    tracing::warn!("a pushed batch was refused by the replay: {e}");
                    self.stats
                        .rejected
                        .fetch_add(batch.len() as u64, Ordering::Relaxed);
                    0
                }
            },
        }
    }
}

impl ActorHub for ChannelHub {
    fn serve(
        &mut self,
        algo: &mut dyn Algorithm,
        replay: &mut ReplayBuffer,
        updates: u64,
        wait: Option<Duration>,
    ) -> gyro_learner::Result<usize> {
        let mut added = 0;
        let mut served = false;
        while let Ok(msg) = self.rx.try_recv() {
            served = true;
            added += self.handle(msg, algo, replay, updates);
        }
        if let (false, Some(d)) = (served, wait) {
            let rx = &mut self.rx;
            // The timer must be made inside the runtime, hence the async block.
            match self
                .rt
                .block_on(async { tokio::time::timeout(d, rx.recv()).await })
            {
                Ok(Some(msg)) => {
                    added += self.handle(msg, algo, replay, updates);
                    while let Ok(msg) = self.rx.try_recv() {
                        added += self.handle(msg, algo, replay, updates);
                    }
                }
                // No sender left (cannot happen while the manager holds the port): just wait.
                Ok(None) => std::thread::sleep(d),
                Err(_) => {}
            }
        }
        Ok(added)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn observations_and_batches_are_checked() {
        assert_eq!(check_observations(&[0.0; 18]), Ok(2));
        for (bad, needle) in [
            (vec![], "required"),
            (vec![0.0; 10], "multiple of 9"),
            (vec![0.0; 9 * (MAX_ACT_ROWS + 1)], "limit"),
        ] {
            let e = check_observations(&bad).unwrap_err();
            assert!(e.contains(needle), "{e}");
        }
        let mut nan = vec![0.0; 18];
        nan[12] = f32::NAN;
        let e = check_observations(&nan).unwrap_err();
        assert!(e.contains("row 1") && e.contains("column 3"), "{e}");

        let good = TransitionColumns {
            observations: vec![0.1; 18],
            actions: vec![0.5; 4],
            rewards: vec![-1.0; 2],
            next_observations: vec![0.2; 18],
            terminals: vec![0, 0],
            truncations: vec![0, 1],
        };
        assert_eq!(check_batch(good.clone()).unwrap().len(), 2);
        let mut short = good.clone();
        short.actions.pop();
        assert!(check_batch(short).unwrap_err().contains("actions"));
        let mut inf = good.clone();
        inf.rewards[1] = f32::INFINITY;
        assert!(check_batch(inf).unwrap_err().contains("rewards"));
        let mut flag = good.clone();
        flag.truncations[0] = 2;
        assert!(check_batch(flag).unwrap_err().contains("0 or 1"));
        let empty = TransitionColumns::default();
        assert!(check_batch(empty).unwrap_err().contains("empty"));
    }
}
