//! The cross-crate and cross-process integration tests live in `tests/`; what they share (real
//! `gyro-server` processes, HTTP and SSE clients, temp dirs) is the dev-only crate
//! `gyro-test-support` (`test-support/`), which `server/tests/` uses too.
