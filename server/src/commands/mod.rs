//! The `gyro-server` commands, one file each (the two service commands, `sim` and `learner`,
//! are the `run` functions of [`crate::sim_service`] and [`crate::learner_service`]).

pub mod bench;
pub mod compare;
pub mod dataset;
pub mod health;
pub mod rollout;
pub mod train;
pub mod up;
