//! The algorithms, one file each, read against their spec sections.

pub mod bc;
