//! The algorithms, one file each, read against their spec sections.
//!
//! | module | algorithm |
//! |---|---|
//! | [`bc`] | BC: the flow policy trained by L_BC alone |
//! | [`common`] | what QAM and TRQAM share: critic ensemble + pessimistic target, controlled rollout, lean adjoint, batched adjoint matching, the agent core and its one update |
//! | [`qam`] | QAM, Q-learning with adjoint matching (spec §2) |
//! | [`trqam`] | TRQAM, trust-region QAM with adaptive λ (spec §3; `internal`, `fixed`, `external` λ) |

pub mod bc;
pub mod common;
pub mod fql;
pub mod parpi;
pub mod qam;
pub mod sac;
pub mod td3;
pub mod trqam;

pub use common::{AmConfig, AmCore};
pub use parpi::{CriticKind, Discrepancy, Parpi, ParpiConfig};
pub use qam::{Qam, QamConfig};
pub use sac::{Sac, SacConfig};
pub use td3::{Td3, Td3Config};
pub use trqam::{LambdaMode, Trqam, TrqamConfig};
