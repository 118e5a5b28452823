//! Fuzz target: bytes as a `gyro.sim.v1` Session stream or unary request, decoded with prost and
//! answered by the simulator's real session handler (`gyro_server::request_check::sim_input`),
//! which asserts the protocol's invariants. A panic or an abort is a finding.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    gyro_server::request_check::sim_input(data);
});
