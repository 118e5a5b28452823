//! Off-policy learning for the gyroscope (TRQAM, QAM, ParPI, TD3, SAC, BC, FQL).
//!
//! Under construction: the crate currently holds no algorithm. Environments are reached only
//! through the `gyro-sim` crate's batched environment.
