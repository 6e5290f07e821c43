//! Helpers shared by the CLI integration tests: the built binary, the repository root,
//! running a command to (exit code, stdout, stderr), and a tiny fold to evaluate.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_visionnet"))
}

pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

pub fn run(cmd: &mut Command) -> (i32, String, String) {
    let Output {
        status,
        stdout,
        stderr,
    } = cmd.output().expect("the binary runs");
    (
        status.code().unwrap_or(-1),
        String::from_utf8(stdout).unwrap(),
        String::from_utf8(stderr).unwrap(),
    )
}

/// A data folder holding one fold, `tiny`, whose `test/a.csv` has three walkers over 21 frames
/// along x at 1 m/s, at y = 0, 0.15 and 3 m: two windows, two of the walkers 0.15 m apart
/// side by side. (Not every test file uses it.)
#[allow(dead_code)]
pub fn tiny_fold() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let test = dir.path().join("tiny/test");
    std::fs::create_dir_all(&test).unwrap();
    let mut text = String::from("frame,agent_id,x,y\n");
    for f in 0..21 {
        for (a, y) in [0.0, 0.15, 3.0].iter().enumerate() {
            text += &format!("{},{},{},{}\n", f * 10, a, 0.4 * f as f64, y);
        }
    }
    std::fs::write(test.join("a.csv"), text).unwrap();
    dir
}
