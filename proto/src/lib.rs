//! Protocol buffers and generated gRPC code (tonic, prost) of the gyro services.
//!
//! - [`sim::v1`]: the batched simulator service `gyro.sim.v1.Simulator`;
//! - [`learner::v1`]: the learner service `gyro.learner.v1.Learner` (runs, metrics, policies);
//! - [`SIM_FILE_DESCRIPTOR_SET`], [`LEARNER_FILE_DESCRIPTOR_SET`]: each service's encoded
//!   descriptors, for its server's gRPC reflection.

pub mod sim {
    pub mod v1 {
        tonic::include_proto!("gyro.sim.v1");
    }
}

pub mod learner {
    pub mod v1 {
        tonic::include_proto!("gyro.learner.v1");
    }
}

/// Encoded `FileDescriptorSet` of `gyro.sim.v1` only (the sim server's reflection).
pub const SIM_FILE_DESCRIPTOR_SET: &[u8] =
    tonic::include_file_descriptor_set!("gyro_sim_descriptor");

/// Encoded `FileDescriptorSet` of `gyro.learner.v1` only (the learner server's reflection).
pub const LEARNER_FILE_DESCRIPTOR_SET: &[u8] =
    tonic::include_file_descriptor_set!("gyro_learner_descriptor");

#[cfg(test)]
mod tests {
    use super::sim::v1::*;
    use prost::Message;

    #[test]
    fn step_messages_round_trip_with_packed_arrays() {
        let msg = StepResponse {
            observations: vec![0.5; 18],
            rewards: vec![-1.0, 0.0],
            terminated: vec![0, 0],
            truncated: vec![1, 0],
            first: vec![0, 1],
        };
        let bytes = msg.encode_to_vec();
        // packed: 18 floats = 72 bytes plus a few bytes of tags and lengths
        assert!(bytes.len() < 72 + 8 + 30, "{}", bytes.len());
        assert_eq!(StepResponse::decode(bytes.as_slice()).unwrap(), msg);
        assert!(
            StepResponse::decode(&b"\xff\xff\xff"[..]).is_err(),
            "garbage is an error, not a panic"
        );
    }

    fn mentions(set: &[u8], name: &[u8]) -> bool {
        set.windows(name.len()).any(|w| w == name)
    }

    #[test]
    fn each_descriptor_set_names_its_own_service_only() {
        let (sim, learner) = (
            super::SIM_FILE_DESCRIPTOR_SET,
            super::LEARNER_FILE_DESCRIPTOR_SET,
        );
        assert!(mentions(sim, b"gyro.sim.v1") && mentions(sim, b"Simulator"));
        assert!(!mentions(sim, b"gyro.learner.v1"));
        assert!(mentions(learner, b"gyro.learner.v1") && mentions(learner, b"Learner"));
        assert!(!mentions(learner, b"gyro.sim.v1"));
    }

    #[test]
    fn run_spec_optional_fields_distinguish_absent_from_zero() {
        use super::learner::v1::RunSpec;
        let absent = RunSpec {
            algo: "bc".into(),
            ..RunSpec::default()
        };
        let zero = RunSpec {
            offline_steps: Some(0),
            ..absent.clone()
        };
        let a = RunSpec::decode(absent.encode_to_vec().as_slice()).unwrap();
        let z = RunSpec::decode(zero.encode_to_vec().as_slice()).unwrap();
        assert_eq!(a.offline_steps, None);
        assert_eq!(z.offline_steps, Some(0));
    }
}
