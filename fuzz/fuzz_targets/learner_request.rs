//! Fuzz target: bytes as a `gyro.learner.v1` request (protobuf) or an HTTP `POST /api/runs` JSON
//! body, decoded and validated as StartRun does (`gyro_server::request_check::learner_input`:
//! conversion, `spec::plan`, and re-planning of an accepted spec). A panic or an abort is a
//! finding.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    gyro_server::request_check::learner_input(data);
});
