//! The `sim` command on its own, until `surgnav-server sim` wires it in:
//! `cargo run --release -p surgnav-sim --example sim -- pivot --config APP.toml --out DIR`.

use clap::Parser;

#[derive(Parser)]
#[command(
    name = "sim",
    about = "Writes a synthetic headset-camera frame sequence"
)]
struct Cli {
    #[command(flatten)]
    sim: surgnav_sim::cli::SimArgs,
}

fn main() -> anyhow::Result<()> {
    surgnav_sim::cli::run(&Cli::parse().sim)
}
