//! The sim server's limits: `gyro-server sim`'s options ([`SimArgs`]), the limits a
//! [`SimService`](super::SimService) enforces ([`SimConfig`]) and the check that they fit
//! together (every batch the server accepts can be stepped in one message).

use std::net::SocketAddr;

use clap::Args;
use gyro_sim::OBS_DIM;

/// Default `--max-instances`.
pub const DEFAULT_MAX_INSTANCES: usize = 65_536;
/// Default `--max-batches`.
pub const DEFAULT_MAX_BATCHES: usize = 64;
/// Default `--max-total-instances` (about 200 MB of simulator state).
pub const DEFAULT_MAX_TOTAL_INSTANCES: usize = 1 << 20;
/// Default `--max-message-bytes`: 8 MiB, room for a 65536-instance step (2.8 MB) with margin.
pub const DEFAULT_MAX_MESSAGE_BYTES: usize = 8 << 20;

/// Arguments of `gyro-server sim`.
#[derive(Args, Debug, Clone)]
pub struct SimArgs {
    /// Address to listen on (port 0: any free port; the chosen address is printed on stdout).
    #[arg(long, env = "GYRO_SIM_LISTEN", default_value = "127.0.0.1:50051")]
    pub listen: SocketAddr,
    /// Largest number of instances in one batch.
    #[arg(long, default_value_t = DEFAULT_MAX_INSTANCES)]
    pub max_instances: usize,
    /// Largest number of batches open at once on this server.
    #[arg(long, default_value_t = DEFAULT_MAX_BATCHES)]
    pub max_batches: usize,
    /// Largest number of instances over all open batches.
    #[arg(long, default_value_t = DEFAULT_MAX_TOTAL_INSTANCES)]
    pub max_total_instances: usize,
    /// Threads stepping each batch: 1 steps on one thread, k > 1 on a pool of k per batch, 0 on
    /// a pool shared by all batches (one thread per core).
    #[arg(long, env = "GYRO_SIM_BATCH_THREADS", default_value_t = 1)]
    pub batch_threads: usize,
    /// Largest gRPC message received or sent, in bytes (must fit a max-instances step).
    #[arg(long, default_value_t = DEFAULT_MAX_MESSAGE_BYTES)]
    pub max_message_bytes: usize,
}

/// Limits and settings of a [`SimService`](super::SimService).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SimConfig {
    pub max_instances: usize,
    pub max_batches: usize,
    pub max_total_instances: usize,
    pub batch_threads: usize,
    pub max_message_bytes: usize,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            max_instances: DEFAULT_MAX_INSTANCES,
            max_batches: DEFAULT_MAX_BATCHES,
            max_total_instances: DEFAULT_MAX_TOTAL_INSTANCES,
            batch_threads: 1,
            max_message_bytes: DEFAULT_MAX_MESSAGE_BYTES,
        }
    }
}

impl From<&SimArgs> for SimConfig {
    fn from(a: &SimArgs) -> Self {
        SimConfig {
            max_instances: a.max_instances,
            max_batches: a.max_batches,
            max_total_instances: a.max_total_instances,
            batch_threads: a.batch_threads,
            max_message_bytes: a.max_message_bytes,
        }
    }
}

/// Upper bound of the encoded size of an `count`-instance step response, wrapped in a
/// `SessionResponse` (see the limits in sim.proto).
pub fn step_message_bytes(count: usize) -> usize {
    count * (OBS_DIM * 4 + 4 + 3) + 64
}

impl SimConfig {
    /// Checks the limits are consistent: every batch the server accepts can be stepped.
    pub fn validate(&self) -> anyhow::Result<()> {
        let max = gyro_sim::batch::MAX_BATCH;
        anyhow::ensure!(
            (1..=max).contains(&self.max_instances),
            "--max-instances must be in 1..={max}, got {}",
            self.max_instances
        );
        anyhow::ensure!(self.max_batches >= 1, "--max-batches must be at least 1");
        anyhow::ensure!(
            self.max_total_instances >= self.max_instances,
            "--max-total-instances ({}) must be at least --max-instances ({})",
            self.max_total_instances,
            self.max_instances
        );
        anyhow::ensure!(
            self.batch_threads <= 1024,
            "--batch-threads must be at most 1024, got {}",
            self.batch_threads
        );
        let needed = step_message_bytes(self.max_instances);
        anyhow::ensure!(
            self.max_message_bytes >= needed,
            "--max-message-bytes {} is too small for a {}-instance step ({needed} bytes)",
            self.max_message_bytes,
            self.max_instances
        );
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gyro_proto::sim::v1 as pb;

    #[test]
    fn default_limits_fit_a_full_step_in_a_message() {
        SimConfig::default().validate().unwrap();
        assert!(step_message_bytes(DEFAULT_MAX_INSTANCES) < 4 << 20);
        let small = SimConfig {
            max_message_bytes: 1 << 20,
            ..SimConfig::default()
        };
        assert!(small.validate().is_err());
    }

    #[test]
    fn step_message_bound_holds_for_an_encoded_message() {
        for n in [1usize, 7, 1000] {
            let msg = pb::SessionResponse {
                sequence: u64::MAX,
                response: Some(pb::session_response::Response::Step(pb::StepResponse {
                    observations: vec![1.0; n * OBS_DIM],
                    rewards: vec![1.0; n],
                    terminated: vec![1; n],
                    truncated: vec![1; n],
                    first: vec![1; n],
                })),
            };
            let len = prost::Message::encoded_len(&msg);
            assert!(len <= step_message_bytes(n), "{n}: {len}");
        }
    }
}
