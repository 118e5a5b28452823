//! The kit: what the off-policy algorithms share, written once. Algorithms import from here and
//! never from each other.
//!
//! | module | its one job |
//! |---|---|
//! | [`config`] | `key=value` settings: parsers, reflection over flat serde configs, JSON round trip |
//! | [`flops`] | FLOP estimates of one update (spec §8's row-forward count) |
//! | [`fork`] | two-way fork–join of an update's independent parts on a persistent helper thread |
//! | [`lanes`] | an update's batch as two lanes of rows on both cores, their gradients merged |
//! | [`tensors`] | batch tensors, TD target, observations in / actions out, one clipped Adam step |
//! | [`checkpoint`] | the checkpoint `state.json` (algorithm, configuration, counters), exact f64s |
//! | [`deterministic`] | TD3's configuration and the deterministic-actor core TD3 and TD3+BC compose |
//! | [`ensemble`] | the critic ensemble's TD loss (hand-written gradient too) and ∇_a of its mean |
//! | [`twin_critic`] | twin critics on [s; a] with Polyak targets |
//! | [`tanh_gaussian`] | the tanh-Gaussian policy and its stable log-density |
//! | [`soft`] | SAC's configuration and the soft actor-critic core SAC and ParPI share |
//! | `testkit` | (tests only) random and bandit batches, exact-resume checks, 2×2 Gaussian algebra |

pub mod checkpoint;
pub mod config;
pub mod deterministic;
pub mod ensemble;
pub mod flops;
pub mod fork;
pub mod lanes;
pub mod soft;
pub mod tanh_gaussian;
pub mod tensors;
#[cfg(test)]
pub(crate) mod testkit;
pub mod twin_critic;

pub use checkpoint::*;
pub use config::*;
pub use deterministic::*;
pub use ensemble::*;
pub use flops::*;
pub use fork::*;
pub use lanes::*;
pub use soft::*;
pub use tanh_gaussian::*;
pub use tensors::*;
pub use twin_critic::*;
