//! Tracks files as people have them: text agent ids, other frame rates (`--fps`, a
//! `timestamp` column), output paths that are wrong, and the data shipped with the project.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

mod common;
use common::{bin, repo, run};

fn example() -> PathBuf {
    repo().join("examples/zara_crossing.csv")
}

/// `(agent, frame, [x, y])` rows of the example, 2.5 Hz, frame ids stepping by 10.
fn example_rows() -> Vec<(String, i64, [f64; 2])> {
    let text = std::fs::read_to_string(example()).unwrap();
    text.lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (
                f[1].to_string(),
                f[0].parse().unwrap(),
                [f[2].parse().unwrap(), f[3].parse().unwrap()],
            )
        })
        .collect()
}

/// Predicted CSV rows as agent -> positions in step order, and the frame column's values.
fn predictions(csv: &str) -> (BTreeMap<String, Vec<[f64; 2]>>, Vec<String>) {
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(&header[..4], ["frame", "agent_id", "x", "y"]);
    let mut by_agent: BTreeMap<String, Vec<[f64; 2]>> = BTreeMap::new();
    let mut frames = Vec::new();
    for l in lines {
        let f: Vec<&str> = l.split(',').collect();
        if frames.last() != Some(&f[0].to_string()) {
            frames.push(f[0].to_string());
        }
        by_agent
            .entry(f[1].to_string())
            .or_default()
            .push([f[2].parse().unwrap(), f[3].parse().unwrap()]);
    }
    (by_agent, frames)
}

fn predict(file: &Path, extra: &[&str]) -> (String, String) {
    let (code, out, err) = run(bin().arg("predict").arg(file).args(extra));
    assert_eq!(code, 0, "{err}");
    (out, err)
}

fn max_gap(a: &BTreeMap<String, Vec<[f64; 2]>>, b: &BTreeMap<String, Vec<[f64; 2]>>) -> f64 {
    assert_eq!(a.len(), b.len());
    let mut gap: f64 = 0.0;
    for (pa, pb) in a.values().zip(b.values()) {
        assert_eq!(pa.len(), 12);
        for (p, q) in pa.iter().zip(pb) {
            gap = gap.max((p[0] - q[0]).abs()).max((p[1] - q[1]).abs());
        }
    }
    gap
}

/// The id each numeric id of the example gets in the text-id version.
fn text_id(id: &str) -> String {
    match id.parse::<i64>().unwrap() % 3 {
        0 => format!("ped_{id}"),
        1 => format!("4f3c2a8e-1b9d-4c7e-9a0f-{id:0>12}"),
        _ => format!("Biker/{id}"),
    }
}

#[test]
fn text_ids_round_trip_through_csv_json_and_renders() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("named.csv");
    let mut text = String::from("frame,agent_id,x,y\n");
    for (id, frame, p) in example_rows() {
        text += &format!("{frame},{},{},{}\n", text_id(&id), p[0], p[1]);
    }
    std::fs::write(&file, text).unwrap();

    let (numeric, _) = predictions(&predict(&example(), &[]).0);
    let (named, _) = predictions(&predict(&file, &[]).0);
    let renamed: BTreeMap<String, Vec<[f64; 2]>> = numeric
        .iter()
        .map(|(id, p)| (text_id(id), p.clone()))
        .collect();
    // The same tracks under other names: the same predictions (f32 blocking may differ).
    assert!(
        max_gap(&renamed, &named) < 1e-4,
        "{}",
        max_gap(&renamed, &named)
    );

    let (json, _) = predict(&file, &["--format", "json"]);
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    let ids: Vec<&str> = v["agents"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["agent_id"].as_str().unwrap())
        .collect();
    let mut expected: Vec<&str> = renamed.keys().map(String::as_str).collect();
    expected.sort();
    assert_eq!(ids, expected);

    let renders = dir.path().join("renders");
    predict(&file, &["--render", renders.to_str().unwrap()]);
    let mut names: Vec<String> = std::fs::read_dir(&renders)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names.len(), renamed.len());
    assert!(
        names.contains(&"agent_Biker_77.png".to_string()),
        "{names:?}"
    );
    assert!(names.iter().all(|n| !n.contains('/')));
}

/// The example at 10 Hz: each 0.4 s step split into four frames by linear interpolation,
/// frame ids counting 10 Hz frames.
fn example_at_10_hz(with_timestamps: bool) -> String {
    let mut by_agent: BTreeMap<String, BTreeMap<i64, [f64; 2]>> = BTreeMap::new();
    for (id, frame, p) in example_rows() {
        by_agent.entry(id).or_default().insert(frame, p);
    }
    let mut text = String::from(if with_timestamps {
        "frame,agent_id,x,y,timestamp\n"
    } else {
        "frame,agent_id,x,y\n"
    });
    let mut row = |frame: i64, id: &str, p: [f64; 2]| {
        text += &format!("{frame},{id},{},{}", p[0], p[1]);
        if with_timestamps {
            // An epoch a long way from zero, as real exports have.
            text += &format!(",{}", 1_700_000_000.0 + frame as f64 * 0.1);
        }
        text.push('\n');
    };
    for (id, track) in &by_agent {
        let frames: Vec<&i64> = track.keys().collect();
        for pair in frames.windows(2) {
            let (f0, f1) = (*pair[0], *pair[1]);
            if f1 - f0 != 10 {
                continue;
            }
            let (a, b) = (track[&f0], track[&f1]);
            for k in 0..4 {
                let w = k as f64 / 4.0;
                row(
                    f0 * 4 / 10 + k,
                    id,
                    [a[0] + w * (b[0] - a[0]), a[1] + w * (b[1] - a[1])],
                );
            }
        }
        let last = *frames[frames.len() - 1];
        row(last * 4 / 10, id, track[&last]);
    }
    text
}

#[test]
fn ten_hz_with_fps_gives_the_two_and_a_half_hz_predictions() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("z10.csv");
    std::fs::write(&file, example_at_10_hz(false)).unwrap();
    let (slow, slow_frames) = predictions(&predict(&example(), &[]).0);
    let (out, err) = predict(&file, &["--fps", "10"]);
    assert!(err.contains("every 4th frame"), "{err}");
    let (fast, fast_frames) = predictions(&out);
    let gap = max_gap(&slow, &fast);
    assert!(gap < 0.01, "{gap} m");
    // Frame ids on the input's clock: 5380 at 25 fps ids is 2152 at 10 fps, then every 4.
    assert_eq!(slow_frames[0], "5390");
    let expected: Vec<String> = (1..=12).map(|k| (2152 + 4 * k).to_string()).collect();
    assert_eq!(fast_frames, expected);

    // The same file read as if at 12 fps: interpolated, frame ids between frames.
    let (out, err) = predict(&file, &["--fps", "12"]);
    assert!(err.contains("interpolated linearly"), "{err}");
    let (_, frames) = predictions(&out);
    assert_eq!(frames[0], "2156.8");

    // The same with a timestamp column, no --fps.
    let stamped = dir.path().join("z10_ts.csv");
    std::fs::write(&stamped, example_at_10_hz(true)).unwrap();
    let (out, _) = predict(&stamped, &[]);
    assert!(out.starts_with("frame,agent_id,x,y,timestamp\n"), "{out}");
    let (by_time, frames) = predictions(&out);
    assert!(max_gap(&slow, &by_time) < 0.01);
    assert_eq!(frames, expected);
}

#[test]
fn a_frame_step_that_does_not_fit_is_refused() {
    // The 2.5 Hz example declared as 10 fps: rows 1 s apart, the model steps 0.4 s.
    let (code, out, err) = run(bin().arg("predict").arg(example()).args(["--fps", "10"]));
    assert_eq!(code, 2, "{err}");
    assert!(out.is_empty());
    assert!(err.contains("zara_crossing.csv"), "{err}");
    assert!(
        err.contains("1 s apart (a step of 10 frame ids at 10 fps)"),
        "{err}"
    );
    assert!(err.contains("model's step of 0.4 s"), "{err}");
}

#[test]
fn out_errors_name_the_users_path() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nowhere").join("pred.csv");
    let (code, _, err) = run(bin()
        .arg("predict")
        .arg(example())
        .arg("--out")
        .arg(&missing));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains(&missing.display().to_string()), "{err}");
    assert!(err.contains("does not exist"), "{err}");
    assert!(!err.contains(".pred.csv.tmp"), "{err}");
    let (code, _, err) = run(bin()
        .arg("predict")
        .arg(example())
        .arg("--out")
        .arg(dir.path()));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("is a folder"), "{err}");
}

#[test]
fn eval_runs_on_the_shipped_data_from_anywhere() {
    let elsewhere = tempfile::tempdir().unwrap();
    let (code, out, err) = run(bin()
        .current_dir(elsewhere.path())
        .env_remove("VISIONNET_DATA")
        .args(["eval", "--fold", "zara1", "--model", "cv"]));
    assert_eq!(code, 0, "{err}");
    let all = out.lines().find(|l| l.starts_with("all")).unwrap();
    let cols: Vec<&str> = all.split_whitespace().collect();
    assert_eq!(
        &cols[..5],
        ["all", "602", "2253", "0.431", "0.960"],
        "{out}"
    );
}

#[test]
fn eval_warns_when_the_built_in_model_has_seen_the_fold() {
    let (code, _, err) = run(bin().args(["eval", "--fold", "eth", "--stride", "50"]));
    assert_eq!(code, 0, "{err}");
    assert!(
        err.contains("warning: the built-in model was trained on part of biwi_eth"),
        "{err}"
    );
    assert!(err.contains("visionnet-compact-eth.safetensors"), "{err}");
    let (code, _, err) = run(bin()
        .args(["eval", "--fold", "eth", "--stride", "50", "--weights"])
        .arg(repo().join("weights/visionnet-compact-eth.safetensors")));
    assert_eq!(code, 0, "{err}");
    assert!(!err.contains("warning"), "{err}");
}
