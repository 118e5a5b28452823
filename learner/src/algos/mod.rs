//! The algorithms, one file each, read against their spec sections, and what they share.
//!
//! | module | what |
//! |---|---|
//! | [`registry`] | the one list of algorithms: name → build, load, variant label, FLOP estimate, settings |
//! | [`kit`] | what every actor-critic shares: config parsing, tensor helpers, checkpoint state, critics, the tanh-Gaussian, the soft actor-critic core, a test kit |
//! | [`adjoint`] | adjoint matching (QAM and TRQAM): the memoryless rollout, lean adjoint, the AM loss, the agent core |
//! | [`bc`] | BC: the flow policy trained by L_BC alone (spec §1) |
//! | [`qam`] | QAM, Q-learning with adjoint matching (spec §2) |
//! | [`trqam`] | TRQAM, trust-region QAM with adaptive λ (spec §3; `internal`, `fixed`, `external` λ) |
//! | [`fql`] | FQL, flow Q-learning with a one-step policy (spec §4) |
//! | [`parpi`] | ParPI, particle-based policy improvement (spec §5), its discriminator in `parpi/discriminator.rs` |
//! | [`sac`] | SAC v2 with automatic temperature (spec §6) |
//! | [`td3`] | TD3 (spec §6), with the report's preset |
//! | [`td3bc`] | TD3+BC (Fujimoto & Gu 2021): TD3 with a behaviour-cloning term in the actor loss |
//!
//! Adding an algorithm: its file here and one line in [`registry::REGISTRY`].

pub mod adjoint;
pub mod bc;
pub mod fql;
pub mod kit;
pub mod parpi;
pub mod qam;
pub mod registry;
pub mod sac;
pub mod td3;
pub mod td3bc;
pub mod trqam;

pub use adjoint::{AmConfig, AmCore};
pub use parpi::{CriticKind, Discrepancy, Parpi, ParpiConfig};
pub use qam::{Qam, QamConfig};
pub use sac::{Sac, SacConfig};
pub use td3::{Td3, Td3Config};
pub use trqam::{LambdaMode, Trqam, TrqamConfig};
