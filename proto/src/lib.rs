//! Protocol buffers and generated gRPC code (tonic, prost) of the gyro services.
//!
//! - [`sim::v1`]: the batched simulator service `gyro.sim.v1.Simulator`;
//! - [`learner::v1`]: the learner service `gyro.learner.v1.Learner` (runs, metrics, policies);
//! - [`dm_env_rpc::v1`]: DeepMind's environment protocol `dm_env_rpc.v1.Environment`, served by
//!   the sim server beside its own service (messages written from the protocol's documented
//!   field numbers; see `proto/dm_env_rpc/v1/dm_env_rpc.proto`), with [`google::rpc::Status`],
//!   its error payload;
//! - [`SIM_FILE_DESCRIPTOR_SET`], [`LEARNER_FILE_DESCRIPTOR_SET`],
//!   [`DM_ENV_RPC_FILE_DESCRIPTOR_SET`]: each service's encoded descriptors, for its server's
//!   gRPC reflection.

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

/// The `google.protobuf` types the dm_env_rpc messages use (`Any`), for clients of this crate.
pub use prost_types;

pub mod dm_env_rpc {
    pub mod v1 {
        tonic::include_proto!("dm_env_rpc.v1");
    }
}

/// `google.rpc.Status` (the error of a dm_env_rpc `EnvironmentResponse`): prost-types has the
/// `google.protobuf` types but not `google.rpc`.
pub mod google {
    pub mod rpc {
        tonic::include_proto!("google.rpc");
    }
}

/// Encoded `FileDescriptorSet` of `gyro.sim.v1` only (the sim server's reflection).
pub const SIM_FILE_DESCRIPTOR_SET: &[u8] =
    tonic::include_file_descriptor_set!("gyro_sim_descriptor");

/// Encoded `FileDescriptorSet` of `gyro.learner.v1` only (the learner server's reflection).
pub const LEARNER_FILE_DESCRIPTOR_SET: &[u8] =
    tonic::include_file_descriptor_set!("gyro_learner_descriptor");

/// Encoded `FileDescriptorSet` of `dm_env_rpc.v1` with its imports (`google.rpc.Status`,
/// `google.protobuf.Any`), for the sim server's reflection.
pub const DM_ENV_RPC_FILE_DESCRIPTOR_SET: &[u8] =
    tonic::include_file_descriptor_set!("dm_env_rpc_descriptor");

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
    fn dm_env_rpc_descriptor_set_holds_the_environment_and_its_imports_only() {
        use prost::Message;
        let set =
            prost_types::FileDescriptorSet::decode(super::DM_ENV_RPC_FILE_DESCRIPTOR_SET).unwrap();
        let mut packages: Vec<&str> = set.file.iter().map(|f| f.package()).collect();
        packages.sort_unstable();
        assert_eq!(packages, ["dm_env_rpc.v1", "google.protobuf", "google.rpc"]);
        let dm = set
            .file
            .iter()
            .find(|f| f.package() == "dm_env_rpc.v1")
            .unwrap();
        assert_eq!(dm.service.len(), 1);
        let service = &dm.service[0];
        assert_eq!(service.name(), "Environment");
        let process = &service.method[0];
        assert_eq!(
            (
                process.name(),
                process.input_type(),
                process.output_type(),
                process.client_streaming(),
                process.server_streaming()
            ),
            (
                "Process",
                ".dm_env_rpc.v1.EnvironmentRequest",
                ".dm_env_rpc.v1.EnvironmentResponse",
                true,
                true
            )
        );
    }

    /// Bytes produced by the PyPI package's own classes (dm-env-rpc 1.1.7, protobuf 7):
    /// `EnvironmentResponse(error=Status(code=3, message="bad"))` and
    /// `StepRequest(actions={1: Tensor(floats=[0.5, -1], shape=[2])}, requested_observations=[1, 2])`.
    /// Decoding them with our messages checks the field numbers against the reference.
    #[test]
    fn messages_decode_bytes_encoded_by_the_reference_python_classes() {
        use super::dm_env_rpc::v1 as dm;
        use prost::Message;
        let error = [0x82, 0x01, 0x07, 0x08, 0x03, 0x12, 0x03, b'b', b'a', b'd'];
        let r = dm::EnvironmentResponse::decode(&error[..]).unwrap();
        match r.payload {
            Some(dm::environment_response::Payload::Error(s)) => {
                assert_eq!((s.code, s.message.as_str()), (3, "bad"))
            }
            other => panic!("{other:?}"),
        }
        let step = [
            0x0a, 0x13, 0x08, 0x01, 0x12, 0x0f, 0x0a, 0x0a, 0x0a, 0x08, 0x00, 0x00, 0x00, 0x3f,
            0x00, 0x00, 0x80, 0xbf, 0x7a, 0x01, 0x02, 0x12, 0x02, 0x01, 0x02,
        ];
        let s = dm::StepRequest::decode(&step[..]).unwrap();
        assert_eq!(s.requested_observations, vec![1, 2]);
        let t = &s.actions[&1];
        assert_eq!(t.shape, vec![2]);
        assert_eq!(
            t.payload,
            Some(dm::tensor::Payload::Floats(dm::tensor::FloatArray {
                array: vec![0.5, -1.0]
            }))
        );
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
