//! `surgnav-hmd`: the headset thin client.

use clap::Parser;

/// The streaming client, camera sources and renderer land with the streaming
/// and rendering issues; this binary carries only the version until then.
#[derive(Parser)]
#[command(name = "surgnav-hmd", version, about = "surgnav headset thin client")]
struct Cli {}

fn main() {
    let _cli = Cli::parse();
    eprintln!(
        "surgnav-hmd {} speaks protocol surgnav.v{}; the streaming client is not built yet",
        env!("CARGO_PKG_VERSION"),
        surgnav_proto::PROTOCOL_VERSION
    );
}
