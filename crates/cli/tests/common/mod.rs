//! What the binary's end-to-end tests share: running the binary, scratch folders, reading a
//! run's records.

// Each test file uses its own part of this module.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use serde_json::Value;

/// The phases of a flight that flew its mission and landed, in order (docs/records.md).
pub const PHASES: [&str; 7] = [
    "connecting",
    "params",
    "mocap_wait",
    "takeoff",
    "mission",
    "landing",
    "done",
];

/// The repository's root.
pub fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Run the binary from the repository's root.
pub fn streamline(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_streamline"))
        .current_dir(workspace())
        .args(args)
        .output()
        .unwrap()
}

/// An empty (absent) scratch folder for test `name` of suite `suite`, unique to this process.
pub fn scratch_in(suite: &str, name: &str) -> PathBuf {
    let dir =
        std::env::temp_dir().join(format!("streamline-{suite}-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// A run's `events.jsonl`, one JSON value per line.
pub fn events(dir: &Path) -> Vec<Value> {
    std::fs::read_to_string(dir.join("events.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// A run's `summary.json`.
pub fn summary(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap()
}

/// The `phase` of every phase event, in order.
pub fn phases(ev: &[Value]) -> Vec<&str> {
    ev.iter()
        .filter(|e| e["kind"] == "phase")
        .map(|e| e["phase"].as_str().unwrap())
        .collect()
}
