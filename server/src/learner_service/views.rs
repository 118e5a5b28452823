//! A run as both APIs show it: the stored row ([`RunRow`]) with the live state the manager holds
//! about it while it runs — its remote actors and, on sim servers, how each server stands.
//! `grpc.rs` turns these into `gyro.learner.v1.Run`; `http.rs` serializes them as JSON. Also what
//! the manager's broadcast channel carries to watchers ([`Notice`]).

use std::sync::Arc;

use serde::Serialize;

use super::actors::ActorView;
use super::store::{RunRow, StoredEvent};
use crate::remote_env::{RemoteEnvStatus, SimState};

/// A run as both APIs show it.
#[derive(Clone, Debug, Serialize)]
pub struct RunView {
    #[serde(flatten)]
    pub row: RunRow,
    pub stop_requested: bool,
    /// While running: its remote actors.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub actors: Option<ActorView>,
    /// While running on sim servers: which ones, and how each stands.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sims: Option<SimsView>,
}

/// One sim server of a running run.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct SimView {
    pub url: String,
    pub state: SimState,
    pub failures: u32,
    pub shards: Vec<usize>,
}

/// The sim servers of a running run.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct SimsView {
    pub servers: Vec<SimView>,
    /// Servers connected now.
    pub up: usize,
    /// No server is healthy and the run waits for one.
    pub waiting: bool,
    /// Shards moved to another server after a failure, so far.
    pub rehomes: u64,
}

impl RunView {
    /// The row alone, without live state (a run that is not active, or is just being started).
    pub(super) fn bare(row: RunRow) -> RunView {
        RunView {
            row,
            stop_requested: false,
            actors: None,
            sims: None,
        }
    }
}

impl From<RemoteEnvStatus> for SimsView {
    fn from(status: RemoteEnvStatus) -> SimsView {
        SimsView {
            up: status.servers.iter().filter(|s| s.up).count(),
            servers: status
                .servers
                .into_iter()
                .map(|s| SimView {
                    url: s.url,
                    state: s.state,
                    failures: s.failures,
                    shards: s.shards,
                })
                .collect(),
            waiting: status.waiting,
            rehomes: status.rehomes,
        }
    }
}

/// What the broadcast channel carries.
#[derive(Clone, Debug)]
pub(super) enum Notice {
    Event(Arc<str>, StoredEvent),
    Run(Box<RunView>),
}
