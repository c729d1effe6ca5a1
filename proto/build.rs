//! Compiles proto/surgnav/v1/*.proto with protox (pure Rust: no protoc, no
//! network) and generates prost messages and tonic services from it.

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
    let descriptors = protox::compile(PROTOS, ["proto"])?;
    tonic_prost_build::configure()
        // Frame pixels are shared, not copied, when decoded from a `Bytes` buffer.
        .bytes(".surgnav.v1.CameraFrame.data")
        // Calls whose feature has not landed answer UNIMPLEMENTED.
        .generate_default_stubs(true)
        .compile_fds(descriptors)?;
    Ok(())
}
