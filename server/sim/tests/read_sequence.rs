//! A folder written by `surgnav-server sim` reads back as it was written;
//! a damaged `frames.jsonl` is refused at its line.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests

use clap::Parser;
use surgnav_sequence::{load_gray, read_frames};
use surgnav_sim::cli::{SimArgs, run};

#[derive(Parser)]
struct Command {
    #[command(flatten)]
    args: SimArgs,
}

fn write_sequence(out: &std::path::Path) {
    let config =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/examples/minimal.toml");
    let command = Command::parse_from([
        "sim",
        "head-motion",
        "--config",
        config.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--frames",
        "3",
        "--camera",
        "hl2-760x428",
        "--supersample",
        "1",
    ]);
    run(&command.args).unwrap();
}

#[test]
fn frames_read_back_as_written() {
    let dir = tempfile::tempdir().unwrap();
    write_sequence(dir.path());
    let frames = read_frames(dir.path()).unwrap();
    assert_eq!(frames.len(), 3);
    assert!(
        frames
            .windows(2)
            .all(|w| w[0].timestamp_ns < w[1].timestamp_ns)
    );
    assert_eq!(frames[0].intrinsics.width_px(), 760);
    let (width, height, pixels) = load_gray(&frames[2]).unwrap();
    assert_eq!((width, height), (760, 428));
    assert_eq!(pixels.len(), 760 * 428);
    // The head moves: the recorded camera poses differ.
    assert_ne!(frames[0].hmd_from_camera, frames[2].hmd_from_camera);
}

#[test]
fn a_damaged_line_is_refused_with_its_number() {
    let dir = tempfile::tempdir().unwrap();
    write_sequence(dir.path());
    let path = dir.path().join("frames.jsonl");
    let text = std::fs::read_to_string(&path).unwrap();
    let mut lines: Vec<String> = text.lines().map(str::to_owned).collect();
    // A scaled rotation: the recorded pose is not rigid.
    lines[1] = lines[1].replacen(
        "\"hmd_from_camera\":[[",
        "\"hmd_from_camera\":[[1.5,0,0,0],[",
        1,
    );
    let first_row_end = lines[1].find("],[").map(|i| i + 3).unwrap();
    let second_row_end = lines[1][first_row_end..].find("],[").unwrap() + first_row_end;
    lines[1].replace_range(first_row_end..second_row_end + 3, "");
    std::fs::write(&path, lines.join("\n")).unwrap();
    let error = read_frames(dir.path()).unwrap_err().to_string();
    assert!(error.contains("frames.jsonl:2: hmd_from_camera"), "{error}");
}

#[test]
fn a_missing_folder_names_the_file() {
    let error = read_frames(std::path::Path::new("/nonexistent/sequence"))
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("/nonexistent/sequence/frames.jsonl"),
        "{error}"
    );
}
