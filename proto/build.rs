//! Compiles proto/surgnav/v1/*.proto with protox (pure Rust: no protoc, no
//! network), generates prost messages and tonic services from it, and writes
//! its descriptor set (with imports) for recordings to embed.

use std::error::Error;

const PROTOS: &[&str] = &[
    "surgnav/v1/geometry.proto",
    "surgnav/v1/camera.proto",
    "surgnav/v1/scene.proto",
    "surgnav/v1/tracking.proto",
    "surgnav/v1/step.proto",
    "surgnav/v1/commands.proto",
    "surgnav/v1/device.proto",
    "surgnav/v1/headset.proto",
    "surgnav/v1/control.proto",
];

fn main() -> Result<(), Box<dyn Error>> {
    println!("cargo:rerun-if-changed=proto");
    let mut compiler = protox::Compiler::new(["proto"])?;
    compiler.include_source_info(true).include_imports(true);
    compiler.open_files(PROTOS)?;
    // The descriptor set, embedded in recordings so that any reader decodes their
    // surgnav.v1 messages without our code.
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(
        out.join("surgnav_v1_descriptors.bin"),
        compiler.encode_file_descriptor_set(),
    )?;
    let descriptors = compiler.file_descriptor_set();
    tonic_prost_build::configure()
        // Frame pixels are shared, not copied, when decoded from a `Bytes` buffer.
        .bytes(".surgnav.v1.CameraFrame.data")
        // Calls whose feature has not landed answer UNIMPLEMENTED.
        .generate_default_stubs(true)
        .compile_fds(descriptors)?;
    Ok(())
}
