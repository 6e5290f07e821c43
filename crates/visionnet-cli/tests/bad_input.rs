//! Bad input through the real `visionnet` binary: every tracks-file and weights-file case of
//! the README's "Input format, errors and exit codes" either works as documented or exits
//! with code 2 and a message naming the file, line and column (or the tensor); and a failed
//! run never touches an existing `--out` file.

use std::path::Path;

use serde_json::{json, Map, Value};

mod common;
use common::{bin, repo, run};

/// `predict` on a file holding `bytes`: (exit code, stdout, stderr).
fn predict_bytes(bytes: &[u8], extra: &[&str]) -> (i32, String, String) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("t.csv");
    std::fs::write(&path, bytes).unwrap();
    run(bin().arg("predict").arg(&path).args(extra))
}

/// Asserts exit code 2 and one `visionnet: error: .../t.csv...` line containing `what`.
fn fails_with(bytes: &[u8], what: &str) {
    let (code, out, err) = predict_bytes(bytes, &[]);
    assert_eq!(code, 2, "{err}");
    assert!(out.is_empty(), "{out}");
    assert!(err.starts_with("visionnet: error: "), "{err}");
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(err.contains(what), "`{err}` lacks `{what}`");
}

/// Three walkers over frames `0, 10, ..., 10 (n - 1)`, as CSV with a header.
fn walkers(n: usize) -> Vec<String> {
    let mut rows = Vec::new();
    for f in 0..n {
        for a in 1..=3 {
            rows.push(format!("{},{a},{},{}", f * 10, 0.4 * f as f64, a as f64));
        }
    }
    rows
}

fn csv_text(rows: &[String]) -> String {
    let mut text = String::from("frame,agent_id,x,y\n");
    for r in rows {
        text += r;
        text.push('\n');
    }
    text
}

#[test]
fn malformed_rows_name_file_line_and_column() {
    let good = csv_text(&walkers(8));
    let with_row = |line: &str| format!("{good}{line}\n").into_bytes();
    // Data line 1 is file line 2; the 24 walker rows end on line 25.
    fails_with(
        &with_row("80,1,3"),
        "t.csv:26: row: expected 4 fields, found 3",
    );
    fails_with(
        &with_row("80,1,3,4,5"),
        "t.csv:26: row: expected 4 fields, found 5",
    );
    fails_with(
        &with_row("80,1,abc,4"),
        "t.csv:26: x: `abc` is not a number",
    );
    fails_with(&with_row("80,1,3,NaN"), "t.csv:26: y: `NaN` is not finite");
    fails_with(&with_row("80,1,inf,0"), "t.csv:26: x: `inf` is not finite");
    fails_with(
        &with_row("80,1,-1e30,0"),
        "t.csv:26: x: `-1e30` is out of range",
    );
    fails_with(
        &with_row("80,1,0,1e30"),
        "t.csv:26: y: `1e30` is out of range",
    );
    fails_with(
        &with_row("8.5,1,0,0"),
        "t.csv:26: frame: `8.5` is not an integer frame id",
    );
    fails_with(&with_row("80,,0,0"), "t.csv:26: agent_id: empty agent id");
    fails_with(
        &with_row("30,2,9,9"),
        "t.csv:26: agent_id: agent 2 appears twice in frame 30 (also on line 12)",
    );
    // The error is found wherever the row is, even far from the observed frames.
    let mut early = walkers(8);
    early.insert(1, "0,7,1,?".into());
    fails_with(
        csv_text(&early).as_bytes(),
        "t.csv:3: y: `?` is not a number",
    );
    // ETH/UCY whitespace format.
    fails_with(
        b"0\t1\t0\t0\n10\t1\t0\n",
        "t.csv:2: row: expected 4 fields, found 3",
    );
    fails_with(
        b"frame ped x y\n",
        "t.csv:1: frame: `frame` is not a number",
    );
}

#[test]
fn header_problems() {
    let rows = walkers(8)[..3].join("\n");
    fails_with(
        format!("frame,agent_id,x\n{rows}\n").as_bytes(),
        "t.csv:1: y: required column missing from the header",
    );
    fails_with(
        format!("frame,agent_id,x,y,speed\n{rows}\n").as_bytes(),
        "t.csv:1: speed: unknown column (expected frame, agent_id, x, y, width, type, timestamp)",
    );
    fails_with(b"frame,agent_id,x,x,y\n", "t.csv:1: x: column named twice");
    fails_with(b"frame,agent_id,x,y\n", "t.csv: header but no rows");
    fails_with(
        b"frame,agent_id,x,y\n\n# nothing\n",
        "t.csv: header but no rows",
    );
    fails_with(b"", "t.csv: no rows");
    fails_with(b"\n  \n# only comments\n", "t.csv: no rows");
}

#[test]
fn non_utf8_bytes_name_the_line() {
    let mut bytes = csv_text(&walkers(8)).into_bytes();
    bytes.extend_from_slice(b"80,1,\xff\xfe,0\n");
    fails_with(&bytes, "t.csv:26: x: not UTF-8 text (byte 6 of the line)");
    fails_with(
        b"\xff\xfe0\x001\x00",
        "t.csv:1: row: not UTF-8 text (byte 1 of the line)",
    );
}

#[test]
fn too_few_frames_or_no_complete_agent() {
    fails_with(
        csv_text(&walkers(5)).as_bytes(),
        "t.csv: 5 unique frame(s) up to the end, 8 needed",
    );
    // Agents 1 and 2 alternate: nobody is seen in all 8 frames.
    let mut text = String::from("frame,agent_id,x,y\n");
    for f in 0..8 {
        text += &format!("{},{},0,0\n", f * 10, 1 + f % 2);
    }
    fails_with(text.as_bytes(), "no agent is seen in all 8 frames 0..=70");
    let (code, _, err) = predict_bytes(csv_text(&walkers(10)).as_bytes(), &["--at", "55"]);
    assert_eq!(code, 2);
    assert!(err.contains("frame 55 does not occur in the file"), "{err}");
}

fn predicted_frames(stdout: &str) -> std::collections::BTreeSet<i64> {
    stdout
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().parse().unwrap())
        .collect()
}

#[test]
fn unsorted_rows_give_the_same_prediction() {
    let rows = walkers(12);
    let (code, sorted, err) = predict_bytes(csv_text(&rows).as_bytes(), &[]);
    assert_eq!(code, 0, "{err}");
    let mut shuffled = rows.clone();
    shuffled.reverse();
    shuffled.swap(0, 17);
    shuffled.swap(5, 30);
    let (code, out, err) = predict_bytes(csv_text(&shuffled).as_bytes(), &[]);
    assert_eq!(code, 0, "{err}");
    assert_eq!(out, sorted);
    assert!(err.is_empty(), "{err}");
}

#[test]
fn agents_with_gaps_or_short_tracks_are_skipped_with_a_note() {
    let mut rows = walkers(8);
    // Agent 4 misses frame 30; agent 5 is seen in 3 frames only.
    for f in [0, 1, 2, 4, 5, 6, 7] {
        rows.push(format!("{},4,5,5", f * 10));
    }
    for f in [5, 6, 7] {
        rows.push(format!("{},5,6,6", f * 10));
    }
    let (code, out, err) = predict_bytes(csv_text(&rows).as_bytes(), &[]);
    assert_eq!(code, 0, "{err}");
    assert!(
        err.contains("note: skipped agent(s) 4, 5 (not seen in all 8 observed frames 0..=70)"),
        "{err}"
    );
    let agents: std::collections::BTreeSet<&str> = out
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(1).unwrap())
        .collect();
    assert_eq!(agents.into_iter().collect::<Vec<_>>(), ["1", "2", "3"]);
}

#[test]
fn uneven_frame_steps_are_noted_and_the_common_step_continues() {
    // Frame ids 0, 10, 20, 40, 50, 60, 70, 80: one gap of 20.
    let mut rows = Vec::new();
    for (k, f) in [0, 10, 20, 40, 50, 60, 70, 80].into_iter().enumerate() {
        for a in 1..=2 {
            rows.push(format!("{f},{a},{},{a}", 0.4 * k as f64));
        }
    }
    let (code, out, err) = predict_bytes(csv_text(&rows).as_bytes(), &[]);
    assert_eq!(code, 0, "{err}");
    assert!(
        err.contains("observed frame ids 0, 10, 20, 40, 50, 60, 70, 80 are unevenly spaced"),
        "{err}"
    );
    assert!(err.contains("most common step 10"), "{err}");
    assert_eq!(
        predicted_frames(&out),
        (1..=12).map(|k| 80 + 10 * k).collect()
    );
}

#[test]
fn large_coordinates_within_the_bound_stay_finite() {
    let mut rows = Vec::new();
    for f in 0..8 {
        for a in 1..=2 {
            let x = 9_999_000.0 + 0.4 * f as f64;
            rows.push(format!("{},{a},{x},{}", f * 10, -9_999_000.0 + a as f64));
        }
    }
    let (code, out, err) = predict_bytes(csv_text(&rows).as_bytes(), &[]);
    assert_eq!(code, 0, "{err}");
    for line in out.lines().skip(1) {
        let f: Vec<f64> = line.split(',').map(|v| v.parse().unwrap()).collect();
        assert!(f.iter().all(|v| v.is_finite()), "{line}");
        assert!((f[2] - 9_999_000.0).abs() < 100.0, "{line}");
    }
}

// ---- weights ----------------------------------------------------------------------------

const SHIPPED: &[u8] = include_bytes!("../../../weights/visionnet-compact.safetensors");

/// The tensors (name, header entry, bytes) and metadata of a safetensors file.
fn decode(bytes: &[u8]) -> (Vec<(String, Value, Vec<u8>)>, Value) {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: Map<String, Value> = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let data = &bytes[8 + n..];
    let mut meta = Value::Null;
    let mut tensors = Vec::new();
    for (name, entry) in header {
        if name == "__metadata__" {
            meta = entry;
            continue;
        }
        let o = &entry["data_offsets"];
        let (b, e) = (
            o[0].as_u64().unwrap() as usize,
            o[1].as_u64().unwrap() as usize,
        );
        tensors.push((name, entry, data[b..e].to_vec()));
    }
    (tensors, meta)
}

fn encode(tensors: &[(String, Value, Vec<u8>)], meta: &Value) -> Vec<u8> {
    let mut header = Map::new();
    header.insert("__metadata__".into(), meta.clone());
    let mut data = Vec::new();
    for (name, entry, bytes) in tensors {
        let mut entry = entry.clone();
        entry["data_offsets"] = json!([data.len(), data.len() + bytes.len()]);
        data.extend_from_slice(bytes);
        header.insert(name.clone(), entry);
    }
    let text = serde_json::to_vec(&header).unwrap();
    let mut out = (text.len() as u64).to_le_bytes().to_vec();
    out.extend(text);
    out.extend(data);
    out
}

fn edited(edit: impl FnOnce(&mut Vec<(String, Value, Vec<u8>)>, &mut Value)) -> Vec<u8> {
    let (mut tensors, mut meta) = decode(SHIPPED);
    edit(&mut tensors, &mut meta);
    encode(&tensors, &meta)
}

fn tensor<'a>(
    t: &'a mut [(String, Value, Vec<u8>)],
    name: &str,
) -> &'a mut (String, Value, Vec<u8>) {
    t.iter_mut().find(|(n, ..)| n == name).unwrap()
}

/// `info W` and `predict --weights W` both exit 2 with a message holding every word.
fn weights_fail(bytes: &[u8], words: &[&str]) {
    let dir = tempfile::tempdir().unwrap();
    let w = dir.path().join("w.safetensors");
    std::fs::write(&w, bytes).unwrap();
    let example = repo().join("examples/zara_crossing.csv");
    let (code, out, err) = run(bin().arg("info").arg(&w));
    assert_eq!(code, 2, "info: {err}");
    assert!(out.is_empty());
    let (pcode, pout, perr) = run(bin().arg("predict").arg(&example).arg("--weights").arg(&w));
    assert_eq!(pcode, 2, "predict: {perr}");
    assert!(pout.is_empty());
    for e in [&err, &perr] {
        assert!(e.starts_with("visionnet: error: weights "), "{e}");
        assert_eq!(e.lines().count(), 1, "{e}");
        for word in words.iter().chain(&["w.safetensors"]) {
            assert!(e.contains(word), "`{e}` lacks `{word}`");
        }
    }
}

#[test]
fn edited_shipped_weights_load_through_the_cli() {
    // The editor itself is faithful: an unedited round trip is accepted.
    let dir = tempfile::tempdir().unwrap();
    let w = dir.path().join("w.safetensors");
    std::fs::write(&w, edited(|_, _| {})).unwrap();
    let (code, out, err) = run(bin().arg("info").arg(&w));
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("compact"), "{out}");
}

#[test]
fn bad_weights_exit_2_naming_the_problem() {
    for cut in [0, 7, 100, SHIPPED.len() / 2, SHIPPED.len() - 1] {
        weights_fail(&SHIPPED[..cut], &["not a readable safetensors file"]);
    }
    weights_fail(
        b"frame,agent_id,x,y\n1,2,3,4\n",
        &["not a readable safetensors file"],
    );
    weights_fail(
        &edited(|t, _| t.retain(|(n, ..)| n != "prediction.decode_p.conv_out.bias")),
        &["missing tensor `prediction.decode_p.conv_out.bias`"],
    );
    weights_fail(
        &edited(|t, _| {
            t.push((
                "prediction.bogus".into(),
                json!({"dtype": "F32", "shape": [2]}),
                vec![0; 8],
            ))
        }),
        &["unexpected tensor(s)", "prediction.bogus"],
    );
    weights_fail(
        &edited(|t, _| tensor(t, "interaction.c_p.bias").1["shape"] = json!([4, 2])),
        &["interaction.c_p.bias", "expected shape [8], got [4, 2]"],
    );
    weights_fail(
        &edited(|t, _| tensor(t, "interaction.c_p.bias").1["dtype"] = json!("I32")),
        &["interaction.c_p.bias", "expected dtype F32, got I32"],
    );
    weights_fail(
        &edited(|t, _| {
            tensor(t, "interaction.c_p.bias").2[4..8].copy_from_slice(&f32::NAN.to_le_bytes())
        }),
        &[
            "interaction.c_p.bias",
            "value NaN at flat index 1 is not finite",
        ],
    );
    weights_fail(
        &edited(|_, m| {
            let c = m["config"]
                .as_str()
                .unwrap()
                .replace("\"grid\": 64", "\"grid\": 60");
            m["config"] = json!(c);
        }),
        &["metadata `config`", "grid = 60"],
    );
    weights_fail(
        &edited(|_, m| m["format_version"] = json!("99")),
        &["metadata `format_version`", "99"],
    );
    weights_fail(
        &edited(|_, m| {
            m.as_object_mut().unwrap().remove("config");
        }),
        &["metadata `config`: missing"],
    );
}

#[test]
fn missing_weights_file_exits_2() {
    let dir = tempfile::tempdir().unwrap();
    let w = dir.path().join("nope.safetensors");
    let (code, _, err) = run(bin().arg("info").arg(&w));
    assert_eq!(code, 2);
    assert!(
        err.contains("nope.safetensors") && err.contains("No such file"),
        "{err}"
    );
}

// ---- nothing lost -----------------------------------------------------------------------

fn folder_names(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}

#[test]
fn a_failed_run_leaves_an_existing_out_file_untouched() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("pred.csv");
    let precious = b"precious earlier output\n";
    let bad = dir.path().join("bad.csv");
    std::fs::write(&bad, "frame,agent_id,x,y\n1,2,3,4\n2,2,oops,4\n").unwrap();
    let weights = dir.path().join("w.safetensors");
    std::fs::write(&weights, &SHIPPED[..1000]).unwrap();
    let not_a_dir = dir.path().join("plain-file");
    std::fs::write(&not_a_dir, "x").unwrap();
    let example = repo().join("examples/zara_crossing.csv");
    std::fs::write(&out, precious).unwrap();

    let cases: Vec<(i32, Vec<std::ffi::OsString>)> = vec![
        (2, vec![bad.clone().into()]),
        (
            2,
            vec![example.clone().into(), "--weights".into(), weights.into()],
        ),
        (2, vec![example.clone().into(), "--at".into(), "1".into()]),
        // A --render path that is a file: a bad path, and still nothing written.
        (
            2,
            vec![example.clone().into(), "--render".into(), not_a_dir.into()],
        ),
    ];
    for (want, args) in cases {
        let (code, stdout, err) = run(bin().arg("predict").args(&args).arg("--out").arg(&out));
        assert_eq!(code, want, "{args:?}: {err}");
        assert!(stdout.is_empty());
        assert_eq!(std::fs::read(&out).unwrap(), precious, "{args:?}");
        assert_eq!(
            folder_names(dir.path()),
            ["bad.csv", "plain-file", "pred.csv", "w.safetensors"],
            "a temporary file was left behind"
        );
    }

    // A run that succeeds replaces it whole, through a renamed temporary file.
    let (code, _, err) = run(bin().arg("predict").arg(&example).arg("--out").arg(&out));
    assert_eq!(code, 0, "{err}");
    let text = std::fs::read_to_string(&out).unwrap();
    assert!(text.starts_with("frame,agent_id,x,y\n"), "{text}");
    assert_eq!(text.lines().count(), 1 + 11 * 12);
    assert_eq!(folder_names(dir.path()).len(), 4);

    // An --out in a missing folder is a bad path (2), named as given, and creates nothing.
    let (code, _, err) = run(bin()
        .arg("predict")
        .arg(&example)
        .arg("--out")
        .arg(dir.path().join("no/such/dir/p.csv")));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("no/such/dir/p.csv: cannot write"), "{err}");
    assert_eq!(folder_names(dir.path()).len(), 4);
}
