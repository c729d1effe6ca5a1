//! Compiles the recording's schemas (Foxglove's well-known ones and
//! `surgnav.recording.v1`) with protox (pure Rust: no protoc, no network),
//! generates their prost messages, and writes each file's descriptor set with
//! its imports, which a recording embeds so that any reader can decode it.

use std::error::Error;
use std::path::PathBuf;

const PROTOS: &[&str] = &[
    "foxglove/CompressedImage.proto",
    "foxglove/RawImage.proto",
    "foxglove/CameraCalibration.proto",
    "foxglove/FrameTransforms.proto",
    "surgnav/recording/v1/recording.proto",
];

fn main() -> Result<(), Box<dyn Error>> {
    println!("cargo:rerun-if-changed=proto");
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    let mut compiler = protox::Compiler::new(["proto"])?;
    compiler.include_imports(true);
    compiler.open_files(PROTOS)?;
    let descriptors = compiler.file_descriptor_set();
    std::fs::write(
        out.join("recording_descriptors.bin"),
        compiler.encode_file_descriptor_set(),
    )?;
    prost_build::Config::new()
        .bytes(["."])
        .compile_fds(descriptors)?;
    Ok(())
}
