//! A tracks file of millions of rows through the real binary: `predict` streams it, so its
//! peak memory stays that of a tiny file. Measured, not assumed: the peak resident set of
//! the child processes (`getrusage(RUSAGE_CHILDREN)`), which is why this test has its own
//! test binary (no other test's children are counted).

use std::io::Write;
use std::path::Path;
use std::process::Command;
use std::time::Instant;

const FRAMES: usize = 500_000;
const AGENTS: usize = 5;

#[repr(C)]
struct RUsage {
    utime: [i64; 2],
    stime: [i64; 2],
    maxrss_kib: i64,
    rest: [i64; 13],
}

extern "C" {
    fn getrusage(who: i32, usage: *mut RUsage) -> i32;
}

/// Peak resident set (KiB) of the largest child waited for so far.
#[cfg(target_os = "linux")]
fn children_peak_kib() -> i64 {
    let mut u = RUsage {
        utime: [0; 2],
        stime: [0; 2],
        maxrss_kib: 0,
        rest: [0; 13],
    };
    // SAFETY: `u` is a `struct rusage` of this platform (x86_64/aarch64 Linux layout).
    let rc = unsafe { getrusage(-1, &mut u) };
    assert_eq!(rc, 0);
    u.maxrss_kib
}

fn predict(path: &Path) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_visionnet"))
        .arg("predict")
        .arg(path)
        .args(["--threads", "1"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{stderr}");
    String::from_utf8(out.stdout).unwrap()
}

#[cfg(target_os = "linux")]
#[test]
fn millions_of_rows_stream_in_bounded_memory() {
    let dir = tempfile::tempdir().unwrap();
    // Baseline: a small file, same model and code path.
    let small = dir.path().join("small.txt");
    let mut text = String::new();
    for f in 0..8 {
        for a in 0..AGENTS {
            text += &format!("{}\t{a}\t{}\t{a}\n", f * 10, 0.4 * f as f64);
        }
    }
    std::fs::write(&small, text).unwrap();
    predict(&small);
    let small_kib = children_peak_kib();

    let big = dir.path().join("big.txt");
    let t = Instant::now();
    let mut w = std::io::BufWriter::new(std::fs::File::create(&big).unwrap());
    for f in 0..FRAMES {
        for a in 0..AGENTS {
            // Walkers along x, wrapping every 1000 frames.
            writeln!(w, "{}\t{a}\t{:.2}\t{a}", f * 10, 0.4 * (f % 1000) as f64).unwrap();
        }
    }
    w.flush().unwrap();
    drop(w);
    let bytes = std::fs::metadata(&big).unwrap().len();
    let written = t.elapsed();

    let t = Instant::now();
    let out = predict(&big);
    let took = t.elapsed();
    let big_kib = children_peak_kib();
    eprintln!(
        "{} rows, {:.1} MiB written in {written:.2?}; predict took {took:.2?}; peak RSS: \
         small file {:.1} MiB, big file {:.1} MiB",
        FRAMES * AGENTS,
        bytes as f64 / 1048576.0,
        small_kib as f64 / 1024.0,
        big_kib as f64 / 1024.0
    );
    let last = 10 * (FRAMES as i64 - 1);
    assert!(
        out.starts_with(&format!("frame,agent_id,x,y\n{},0,", last + 10)),
        "{}",
        &out[..200.min(out.len())]
    );
    assert_eq!(out.lines().count(), 1 + AGENTS * 12);
    // Reading the file whole would need more than its size (~44 MiB); streaming needs
    // nothing that grows with it.
    assert!(
        big_kib < small_kib + 8 * 1024,
        "peak RSS {big_kib} KiB on the big file vs {small_kib} KiB on the small one"
    );
    assert!(bytes > 40 << 20);
}
