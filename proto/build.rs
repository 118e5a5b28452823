//! Compiles the .proto files with a vendored protoc, so nothing beyond the Rust toolchain is needed.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protoc = protoc_bin_vendored::protoc_bin_path()?;
    // SAFETY: build scripts are single-threaded; the variable is read by the code generator below.
    unsafe { std::env::set_var("PROTOC", protoc) };
    let out_dir = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    // One descriptor set per service, so each server's reflection lists only what it serves.
    for (proto, descriptor) in [
        ("proto/gyro/sim/v1/sim.proto", "gyro_sim_descriptor.bin"),
        (
            "proto/gyro/learner/v1/learner.proto",
            "gyro_learner_descriptor.bin",
        ),
        // dm_env_rpc v1 (served beside the simulator); its set also carries the imported
        // google/rpc/status.proto and google/protobuf/any.proto, so reflection can resolve them.
        (
            "proto/dm_env_rpc/v1/dm_env_rpc.proto",
            "dm_env_rpc_descriptor.bin",
        ),
    ] {
        tonic_prost_build::configure()
            .file_descriptor_set_path(out_dir.join(descriptor))
            .compile_protos(&[proto], &["proto"])?;
    }
    println!("cargo:rerun-if-changed=proto");
    Ok(())
}
