//! Small pieces several commands and both services share.

pub mod envargs;
pub mod logging;
pub mod memory;
pub mod shutdown;
