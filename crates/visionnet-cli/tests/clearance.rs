//! `--clearance`: `predict` keeps every two predicted paths that far apart, the default is
//! the weights file's own `clearance`, `eval --clearance` applies to the baselines too, and a
//! bad value is a clear error.

use std::collections::BTreeMap;
use std::path::PathBuf;

mod common;
use common::{bin, repo, run, tiny_fold};

fn example() -> PathBuf {
    repo().join("examples/zara_crossing.csv")
}

/// `frame -> [(x, y)]` of a `predict` CSV.
fn positions_by_frame(out: &str) -> BTreeMap<i64, Vec<[f64; 2]>> {
    let mut lines = out.lines();
    assert_eq!(lines.next(), Some("frame,agent_id,x,y"));
    let mut rows = BTreeMap::<i64, Vec<[f64; 2]>>::new();
    for l in lines {
        let r: Vec<&str> = l.split(',').collect();
        rows.entry(r[0].parse().unwrap())
            .or_default()
            .push([r[2].parse().unwrap(), r[3].parse().unwrap()]);
    }
    rows
}

/// The smallest distance between two agents' predictions at one step.
fn closest(rows: &BTreeMap<i64, Vec<[f64; 2]>>) -> f64 {
    rows.values()
        .flat_map(|p| {
            (0..p.len()).flat_map(move |i| {
                (i + 1..p.len()).map(move |j| (p[i][0] - p[j][0]).hypot(p[i][1] - p[j][1]))
            })
        })
        .fold(f64::INFINITY, f64::min)
}

#[test]
fn predict_keeps_the_paths_apart_and_defaults_to_the_files_clearance() {
    let predict = |extra: &[&str]| {
        let (code, out, err) = run(bin().arg("predict").arg(example()).args(extra));
        assert_eq!(code, 0, "{err}");
        out
    };
    let none = positions_by_frame(&predict(&["--clearance", "0"]));
    let wide = positions_by_frame(&predict(&["--clearance", "0.8"]));
    // The example's people come closer than 0.8 m in their plain predictions...
    assert!(closest(&none) < 0.8, "{}", closest(&none));
    // ...and not with the clearance (the CSV's 4 decimals: 1e-4 m per coordinate).
    assert!(closest(&wide) > 0.8 - 3e-4, "{}", closest(&wide));
    // No flag: the built-in file's own setting (`info` shows it).
    let (code, info, err) = run(bin().args(["info", "--json"]));
    assert_eq!(code, 0, "{err}");
    let info: serde_json::Value = serde_json::from_str(&info).unwrap();
    let own = match info["config"]["clearance"].as_f64() {
        Some(c) => c.to_string(),
        None => "0".to_string(),
    };
    assert_eq!(predict(&[]), predict(&["--clearance", &own]));
}

#[test]
fn eval_clearance_applies_to_a_baseline_with_the_hand_computed_result() {
    // Three walkers over 21 frames, two of them 0.15 m apart side by side: two windows.
    let dir = tiny_fold();
    let eval = |extra: &[&str]| -> serde_json::Value {
        let (code, out, err) = run(bin()
            .args([
                "eval", "--fold", "tiny", "--model", "cv", "--json", "--data",
            ])
            .arg(dir.path())
            .args(extra));
        assert_eq!(code, 0, "{err}");
        serde_json::from_str(&out).unwrap()
    };
    let plain = &eval(&[])["overall"];
    assert!((plain["col_pred"].as_f64().unwrap() - 2.0 / 3.0).abs() < 1e-12);
    let kept = eval(&["--clearance", "0.3"]);
    assert_eq!(kept["clearance"].as_f64(), Some(0.3));
    // A baseline has no standing targets of its own to hold.
    assert!(kept["clearance_holds_below"].is_null());
    assert!(eval(&[])["clearance"].is_null());
    let kept = &kept["overall"];
    // The two close walkers are each moved 0.075 m aside: 0.3 m from each other's
    // prediction, 0.225 m from each other's true path, so neither collision is left, and
    // two targets of three are 0.075 m off at every step.
    assert_eq!(kept["col_pred"].as_f64(), Some(0.0));
    assert_eq!(kept["col_gt"].as_f64(), Some(0.0));
    assert!(
        (kept["ade"].as_f64().unwrap() - 0.05).abs() < 1e-9,
        "{}",
        kept["ade"]
    );
    assert!((kept["fde"].as_f64().unwrap() - 0.05).abs() < 1e-9);
}

#[test]
fn eval_names_the_networks_rule_of_who_holds_their_place() {
    // The built-in file's own setting, as `info` shows it, and a `--clearance` keeps the rule.
    let (code, info, err) = run(bin().args(["info", "--json"]));
    assert_eq!(code, 0, "{err}");
    let info: serde_json::Value = serde_json::from_str(&info).unwrap();
    let config = &info["config"];
    let holds = config["clearance_holds_standing"]
        .as_bool()
        .unwrap_or(false);
    let expected = if holds {
        config["standing_speed"].as_f64()
    } else {
        None
    };
    let dir = tiny_fold();
    for extra in [&[][..], &["--clearance", "0.7"][..]] {
        let (code, out, err) = run(bin()
            .args(["eval", "--fold", "tiny", "--json", "--data"])
            .arg(dir.path())
            .args(extra));
        assert_eq!(code, 0, "{err}");
        let report: serde_json::Value = serde_json::from_str(&out).unwrap();
        if config["clearance"].is_null() && extra.is_empty() {
            assert!(report["clearance_holds_below"].is_null());
        } else {
            assert_eq!(
                report["clearance_holds_below"].as_f64(),
                expected,
                "{extra:?}"
            );
        }
    }
}

#[test]
fn a_bad_clearance_is_a_clear_error() {
    for bad in ["-0.4", "NaN", "inf"] {
        let (code, _, err) = run(bin()
            .arg("predict")
            .arg(example())
            .arg(format!("--clearance={bad}")));
        assert_eq!(code, 2, "{bad}: {err}");
        assert!(err.contains("--clearance"), "{bad}: {err}");
        let (code, _, err) = run(bin()
            .args(["eval", "--fold", "hotel", "--model", "cv"])
            .arg(format!("--clearance={bad}")));
        assert_eq!(code, 2, "{bad}: {err}");
        assert!(err.contains("--clearance"), "{bad}: {err}");
    }
}
