//! `predict --modes` (CSV and JSON), `predict --maps` (a safetensors file with the maps and
//! their placement) and `eval --modes` with the metrics of several futures, on real files.

use std::collections::BTreeMap;
use std::path::PathBuf;

mod common;
use common::{bin, repo, run, tiny_fold};

fn example() -> PathBuf {
    repo().join("examples/zara_crossing.csv")
}

/// `(frame, agent) -> [(mode, probability, x, y)]` of a `--modes` CSV.
type Rows = BTreeMap<(i64, String), Vec<(usize, f64, f64, f64)>>;

fn modes_csv(out: &str) -> Rows {
    let mut lines = out.lines();
    assert_eq!(lines.next(), Some("frame,agent_id,mode,probability,x,y"));
    let mut rows = Rows::new();
    for l in lines {
        let r: Vec<&str> = l.split(',').collect();
        assert_eq!(r.len(), 6, "{l}");
        rows.entry((r[0].parse().unwrap(), r[1].to_string()))
            .or_default()
            .push((
                r[2].parse().unwrap(),
                r[3].parse().unwrap(),
                r[4].parse().unwrap(),
                r[5].parse().unwrap(),
            ));
    }
    rows
}

#[test]
fn predict_modes_csv_has_k_modes_summing_to_one_and_mode_1_is_the_prediction() {
    let (code, single, err) = run(bin().arg("predict").arg(example()));
    assert_eq!(code, 0, "{err}");
    let (code, out, err) = run(bin().arg("predict").arg(example()).args(["--modes", "5"]));
    assert_eq!(code, 0, "{err}");
    let rows = modes_csv(&out);
    // 11 agents, 12 steps, 5 modes each.
    assert_eq!(rows.len(), 11 * 12);
    for modes in rows.values() {
        assert_eq!(
            modes.iter().map(|m| m.0).collect::<Vec<_>>(),
            vec![1, 2, 3, 4, 5]
        );
        let total: f64 = modes.iter().map(|m| m.1).sum();
        assert!((total - 1.0).abs() < 1e-4, "{total}");
        assert!(modes[1..].windows(2).all(|w| w[0].1 >= w[1].1));
    }
    // Mode 1's rows are the rows of the plain prediction.
    for l in single.lines().skip(1) {
        let r: Vec<&str> = l.split(',').collect();
        let m = &rows[&(r[0].parse().unwrap(), r[1].to_string())][0];
        assert_eq!(
            (format!("{:.4}", m.2), format!("{:.4}", m.3)),
            (r[2].to_string(), r[3].to_string())
        );
    }
}

#[test]
fn predict_modes_json_lists_the_modes_per_agent() {
    let (code, out, err) = run(bin()
        .arg("predict")
        .arg(example())
        .args(["--modes", "3", "--format", "json"]));
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    for agent in v["agents"].as_array().unwrap() {
        let modes = agent["modes"].as_array().unwrap();
        assert_eq!(modes.len(), 3);
        assert_eq!(modes[0]["predicted"], agent["predicted"]);
        assert_eq!(modes[2]["predicted"].as_array().unwrap().len(), 12);
        let total: f64 = modes
            .iter()
            .map(|m| m["probability"].as_f64().unwrap())
            .sum();
        assert!((total - 1.0).abs() < 1e-9);
    }
}

#[test]
fn bad_modes_and_maps_paths_are_clear_errors() {
    let cases: [(&[&str], &str); 5] = [
        (&["--modes", "0"], "--modes 0"),
        (&["--modes", "5000"], "4096 cells"),
        (&["--modes", "3", "--mirror"], "--mirror"),
        (&["--maps", "/nonexistent/dir/m.safetensors"], "--maps"),
        (&["--maps", "/tmp"], "--maps"),
    ];
    for (args, want) in cases {
        let (code, _, err) = run(bin().arg("predict").arg(example()).args(args));
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(err.contains(want), "{args:?}: {err}");
    }
    let (code, _, err) = run(bin().args(["eval", "--fold", "hotel", "--modes", "0"]));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--modes 0"), "{err}");
    // K = 1 with a view is the averaged prediction, with all the mass.
    let (code, out, err) = run(bin()
        .arg("predict")
        .arg(example())
        .args(["--modes", "1", "--mirror"]));
    assert_eq!(code, 0, "{err}");
    assert!(modes_csv(&out)
        .values()
        .all(|m| m.len() == 1 && m[0].1 == 1.0));
}

/// The safetensors layout: an 8-byte little-endian header length, the JSON header (tensor
/// entries and `__metadata__`), then the data.
#[test]
fn predict_maps_writes_probabilities_and_their_placement() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("maps.safetensors");
    let (code, out, err) = run(bin().arg("predict").arg(example()).arg("--maps").arg(&path));
    assert_eq!(code, 0, "{err}");
    assert!(out.starts_with("frame,agent_id,x,y\n"));
    let bytes = std::fs::read(&path).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let tensor = &header["probability"];
    assert_eq!(tensor["dtype"], "F32");
    assert_eq!(tensor["shape"], serde_json::json!([11, 12, 64, 64]));
    let meta = &header["__metadata__"];
    let json =
        |k: &str| -> serde_json::Value { serde_json::from_str(meta[k].as_str().unwrap()).unwrap() };
    assert_eq!(json("format"), "visionnet-maps");
    assert_eq!(json("agent_ids").as_array().unwrap().len(), 11);
    assert_eq!(json("origin").as_array().unwrap().len(), 11);
    assert_eq!(json("origin")[0].as_array().unwrap().len(), 12);
    assert_eq!(json("heading").as_array().unwrap().len(), 11);
    assert_eq!(json("cell_m"), 0.25);
    assert_eq!(json("grid"), 64);
    assert_eq!(json("predicted_frames")[0], 5390);
    // Every map sums to 1, and its most probable cell lies near the predicted position.
    let (start, end) = (
        tensor["data_offsets"][0].as_u64().unwrap() as usize,
        tensor["data_offsets"][1].as_u64().unwrap() as usize,
    );
    let data: Vec<f32> = bytes[8 + n + start..8 + n + end]
        .chunks(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    assert_eq!(data.len(), 11 * 12 * 64 * 64);
    for map in data.chunks(64 * 64) {
        let total: f64 = map.iter().map(|&p| p as f64).sum();
        assert!((total - 1.0).abs() < 1e-3, "{total}");
    }
    let first_row = out.lines().nth(1).unwrap();
    let r: Vec<f64> = first_row
        .split(',')
        .skip(2)
        .map(|v| v.parse().unwrap())
        .collect();
    let map = &data[..64 * 64];
    let best = (0..map.len())
        .max_by(|&a, &b| map[a].total_cmp(&map[b]))
        .unwrap();
    let (h, w) = ((best / 64) as f64, (best % 64) as f64);
    let (cell, x_min, y_min) = (
        json("cell_m").as_f64().unwrap(),
        json("x_min").as_f64().unwrap(),
        json("y_min").as_f64().unwrap(),
    );
    let (lx, ly) = (x_min + (h + 0.5) * cell, y_min + (w + 0.5) * cell);
    let th = json("heading")[0].as_f64().unwrap();
    let o = &json("origin")[0][0];
    let (ox, oy) = (o[0].as_f64().unwrap(), o[1].as_f64().unwrap());
    let (x, y) = (
        ox + lx * th.cos() - ly * th.sin(),
        oy + lx * th.sin() + ly * th.cos(),
    );
    assert!(
        (x - r[0]).hypot(y - r[1]) < 2.0 * cell,
        "argmax ({x}, {y}) against {r:?}"
    );
}

#[test]
fn eval_modes_reports_min_of_k_nll_and_collisions() {
    // Three walkers over 21 frames, two of them 0.15 m apart side by side: two windows.
    let dir = tiny_fold();
    let eval = |extra: &[&str]| -> serde_json::Value {
        let (code, out, err) = run(bin()
            .args(["eval", "--fold", "tiny", "--json", "--data"])
            .arg(dir.path())
            .args(extra));
        assert_eq!(code, 0, "{err}");
        serde_json::from_str(&out).unwrap()
    };
    let one = &eval(&[])["overall"];
    let many = &eval(&["--modes", "20"])["overall"];
    assert_eq!(
        (one["modes"].as_u64(), many["modes"].as_u64()),
        (Some(1), Some(20))
    );
    assert_eq!(one["ade"], many["ade"]);
    assert!((one["min_ade"].as_f64().unwrap() - one["ade"].as_f64().unwrap()).abs() < 1e-9);
    assert!(many["min_ade"].as_f64().unwrap() <= one["min_ade"].as_f64().unwrap() + 1e-12);
    assert!(many["min_fde"].as_f64().unwrap() <= one["min_fde"].as_f64().unwrap() + 1e-12);
    assert!(many["nll"].as_f64().unwrap().is_finite());
    assert!(many["nll_outside"].as_f64().unwrap() >= 0.0);
    let cv = &eval(&["--model", "cv", "--modes", "20"])["overall"];
    // Constant velocity is exact here; the two close walkers collide, the third does not.
    assert!(cv["min_ade"].as_f64().unwrap() < 1e-9);
    assert!(cv["nll"].is_null());
    assert!((cv["col_pred"].as_f64().unwrap() - 2.0 / 3.0).abs() < 1e-12);
    assert!((cv["col_gt"].as_f64().unwrap() - 2.0 / 3.0).abs() < 1e-12);
    let (code, table, err) = run(bin()
        .args(["eval", "--fold", "tiny", "--model", "cv", "--data"])
        .arg(dir.path()));
    assert_eq!(code, 0, "{err}");
    assert!(
        table.contains("minADE1") && table.contains("Col-II%"),
        "{table}"
    );
}
