//! The real `visionnet` binary on real files: output rows and frame ids, formats, the atomic
//! `--out`, `--render`, `eval` and `info`, and the exit codes of bad input.

use std::path::PathBuf;

mod common;
use common::{bin, repo, run};

fn example() -> PathBuf {
    repo().join("examples/zara_crossing.csv")
}

/// The project's ETH/UCY folds; they ship with the repository, so their absence fails.
fn eth_ucy() -> PathBuf {
    let dir = repo().join("data/eth_ucy");
    assert!(
        dir.join("zara1/test").is_dir(),
        "the ETH/UCY folds are missing from {} (data/eth_ucy is part of the repository)",
        dir.display()
    );
    dir
}

#[test]
fn predict_csv_continues_the_frame_ids() {
    let (code, out, err) = run(bin().arg("predict").arg(example()).args(["--threads", "2"]));
    assert_eq!(code, 0, "{err}");
    let mut lines = out.lines();
    assert_eq!(lines.next(), Some("frame,agent_id,x,y"));
    let rows: Vec<Vec<String>> = lines
        .map(|l| l.split(',').map(String::from).collect())
        .collect();
    // 11 agents seen in all of the last 8 frames (5310..=5380, step 10), 12 steps each.
    assert_eq!(rows.len(), 11 * 12);
    let frames: std::collections::BTreeSet<i64> =
        rows.iter().map(|r| r[0].parse().unwrap()).collect();
    assert_eq!(frames, (1..=12).map(|k| 5380 + 10 * k).collect());
    for r in &rows {
        assert_eq!(r.len(), 4);
        assert!(r[2].parse::<f64>().unwrap().is_finite());
        assert!(r[3].parse::<f64>().unwrap().is_finite());
    }
}

#[test]
fn predict_at_json_and_atomic_out() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("pred.json");
    let (code, stdout, err) = run(bin()
        .arg("predict")
        .arg(example())
        .args(["--at", "5360", "--format", "json", "--out"])
        .arg(&out));
    assert_eq!(code, 0, "{err}");
    assert!(stdout.is_empty());
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(v["observed_frames"][7], 5360);
    assert_eq!(v["predicted_frames"][0], 5370);
    assert_eq!(v["agents"].as_array().unwrap().len(), 11);
    assert_eq!(v["agents"][0]["predicted"].as_array().unwrap().len(), 12);
    // Only the output itself is left in the folder: the temporary file was renamed.
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
}

#[test]
fn predict_reads_stdin_and_notes_skipped_agents() {
    use std::io::Write;
    let mut text = String::new();
    for f in 0..8 {
        text += &format!(
            "{}\t1.0\t{}\t0\n{}\t2.0\t0\t{}\n",
            f * 10,
            0.4 * f as f64,
            f * 10,
            0.3 * f as f64
        );
    }
    text += "70\t3.0\t5\t5\n";
    let mut child = bin()
        .args(["predict", "-"])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(text.as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(0));
    let stdout = String::from_utf8(out.stdout).unwrap();
    assert_eq!(stdout.lines().count(), 1 + 2 * 12);
    assert!(stdout.lines().nth(1).unwrap().starts_with("80,1,"));
    let stderr = String::from_utf8(out.stderr).unwrap();
    assert!(stderr.contains("skipped agent(s) 3"), "{stderr}");
}

#[test]
fn render_writes_one_png_per_target() {
    let data = eth_ucy();
    let dir = tempfile::tempdir().unwrap();
    let (code, _, err) = run(bin()
        .arg("predict")
        .arg(data.join("eth/test/biwi_eth.txt"))
        .args(["--at", "1000", "--render"])
        .arg(dir.path()));
    assert_eq!(code, 0, "{err}");
    let mut names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(
        names,
        ["agent_2.png", "agent_3.png", "agent_6.png", "agent_7.png"]
    );
    let png = std::fs::read(dir.path().join("agent_2.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");

    // Observed early enough that the file holds the 12 frames after it: a ground-truth row
    // below the predicted and filtered-GDAS rows, so a taller page than without it.
    let with_truth = tempfile::tempdir().unwrap();
    let (code, _, err) = run(bin()
        .arg("predict")
        .arg(data.join("zara1/test/crowds_zara01.txt"))
        .args(["--at", "100", "--render"])
        .arg(with_truth.path()));
    assert_eq!(code, 0, "{err}");
    let (w, h) = png_size(&dir.path().join("agent_2.png"));
    let (w_truth, h_truth) = png_size(&with_truth.path().join("agent_3.png"));
    assert_eq!(w, w_truth);
    assert!(h_truth > h, "{h_truth} <= {h}");
}

/// Width and height of a PNG file, checking that it decodes.
fn png_size(path: &std::path::Path) -> (u32, u32) {
    let file = std::io::BufReader::new(std::fs::File::open(path).unwrap());
    let mut reader = png::Decoder::new(file).read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    (info.width, info.height)
}

#[test]
fn render_draws_the_example() {
    let dir = tempfile::tempdir().unwrap();
    let (code, _, err) = run(bin()
        .arg("predict")
        .arg(example())
        .arg("--render")
        .arg(dir.path()));
    assert_eq!(code, 0, "{err}");
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 11);
    let (w, h) = png_size(&dir.path().join("agent_80.png"));
    assert!((1400..=1600).contains(&w), "{w}");
    assert!(h > 1000, "{h}");
}

#[test]
fn bad_input_exits_with_2() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.csv");
    std::fs::write(&bad, "frame,agent_id,x,y\n1,2,3,4\n2,2,oops,4\n").unwrap();
    let (code, _, err) = run(bin().arg("predict").arg(&bad));
    assert_eq!(code, 2);
    assert!(err.starts_with("visionnet: error: "), "{err}");
    assert!(
        err.contains("bad.csv:3: x: `oops` is not a number"),
        "{err}"
    );

    let (code, _, err) = run(bin().arg("predict").arg(dir.path().join("missing.csv")));
    assert_eq!(code, 2);
    assert!(err.contains("missing.csv"), "{err}");

    let (code, _, err) = run(bin().arg("predict").arg(example()).args(["--at", "5300"]));
    assert_eq!(code, 2, "{err}");
    for fps in ["-1", "0", "nan"] {
        let (code, _, err) = run(bin()
            .arg("predict")
            .arg(example())
            .arg(format!("--fps={fps}")));
        assert_eq!(code, 2, "--fps {fps}: {err}");
        assert!(err.contains("--fps"), "{err}");
    }
    let (code, _, _) = run(bin()
        .arg("predict")
        .arg(example())
        .args(["--weights"])
        .arg(&bad));
    assert_eq!(code, 2);
    let (code, _, _) = run(bin().args(["frobnicate"]));
    assert_eq!(code, 2);
    let (code, _, err) = run(bin()
        .args(["eval", "--fold", "nope", "--model", "cv", "--data"])
        .arg(dir.path()));
    assert_eq!(code, 2);
    assert!(err.contains("no fold `nope`"), "{err}");
}

#[test]
fn eval_baseline_table_and_json() {
    let data = eth_ucy();
    let (code, out, err) = run(bin()
        .args(["eval", "--fold", "eth", "--model", "cv", "--data"])
        .arg(&data));
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("biwi_eth.txt"), "{out}");
    let (code, out, err) = run(bin()
        .args([
            "eval", "--fold", "hotel", "--model", "linear", "--json", "--data",
        ])
        .arg(&data));
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["overall"]["windows"], 301);
    assert_eq!(v["overall"]["targets"], 1053);
    assert!(v["overall"]["mse"].is_null());
}

#[test]
fn eval_split_stride_and_views() {
    let data = eth_ucy();
    let report = |extra: &[&str]| {
        let (code, out, err) = run(bin()
            .args(["eval", "--fold", "hotel", "--json", "--data"])
            .arg(&data)
            .args(extra));
        assert_eq!(code, 0, "{err}");
        serde_json::from_str::<serde_json::Value>(&out).unwrap()
    };
    // Constant velocity commutes with the mirror and the turns: the average is the
    // prediction itself.
    let cv = report(&["--model", "cv", "--split", "val", "--stride", "10"]);
    let cv_mirror = report(&[
        "--model",
        "cv",
        "--split",
        "val",
        "--stride",
        "10",
        "--mirror",
        "--turn-standing",
        "0.1",
    ]);
    assert_eq!(cv["split"], "val");
    assert_eq!(
        cv_mirror["predictor"],
        "constant velocity+mirror+turns<0.1m/s"
    );
    assert_eq!(cv["overall"]["windows"], 61);
    assert_eq!(cv["overall"]["targets"], cv_mirror["overall"]["targets"]);
    for k in ["ade", "fde"] {
        let (a, b) = (
            cv["overall"][k].as_f64().unwrap(),
            cv_mirror["overall"][k].as_f64().unwrap(),
        );
        assert!((a - b).abs() < 1e-9, "{k}: {a} vs {b}");
    }
    // The network is not mirror-symmetric: its average is another prediction.
    let weights = repo().join("weights/visionnet-compact-hotel.safetensors");
    let w = weights.to_str().unwrap();
    let net = report(&["--weights", w, "--split", "val", "--stride", "20"]);
    let net_mirror = report(&[
        "--weights",
        w,
        "--split",
        "val",
        "--stride",
        "20",
        "--mirror",
    ]);
    assert_ne!(net["overall"]["ade"], net_mirror["overall"]["ade"]);
    let (code, _, err) = run(bin()
        .args([
            "eval", "--fold", "hotel", "--model", "cv", "--stride", "0", "--data",
        ])
        .arg(&data));
    assert_eq!(code, 2);
    assert!(err.contains("--stride"), "{err}");
    let (code, _, err) = run(bin()
        .args([
            "eval",
            "--fold",
            "hotel",
            "--model",
            "cv",
            "--turn-standing",
            "0",
            "--data",
        ])
        .arg(&data));
    assert_eq!(code, 2);
    assert!(
        err.contains("--turn-standing 0: the speed must be"),
        "{err}"
    );
}

#[test]
fn eval_network_on_a_small_fold_gives_mse() {
    let dir = tempfile::tempdir().unwrap();
    let test = dir.path().join("tiny/test");
    std::fs::create_dir_all(&test).unwrap();
    // Three straight walkers over 21 frames: two 20-frame windows of three targets.
    let mut text = String::from("frame,agent_id,x,y\n");
    for f in 0..21 {
        for a in 0..3 {
            text += &format!("{},{},{},{}\n", f * 10, a, 0.4 * f as f64, a as f64);
        }
    }
    std::fs::write(test.join("a.csv"), text).unwrap();
    let (code, out, err) = run(bin()
        .args(["eval", "--fold", "tiny", "--json", "--data"])
        .arg(dir.path()));
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["overall"]["windows"], 2);
    assert_eq!(v["overall"]["targets"], 6);
    assert!(v["overall"]["mse"].as_f64().unwrap() >= 0.0);
}

#[test]
fn info_shows_config_and_parameters() {
    let (code, out, err) = run(bin().args(["info", "--json"]));
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["preset"], "compact");
    assert_eq!(v["config"]["grid"], 64);
    assert!(v["parameters"]["prediction"].as_u64().unwrap() > 0);
    let (code, out, _) = run(bin()
        .arg("info")
        .arg(repo().join("weights/visionnet-compact.safetensors")));
    assert_eq!(code, 0);
    assert!(
        out.contains("parameters") && out.contains("training"),
        "{out}"
    );
    let (code, _, out) = run(bin().args(["--help"]));
    assert_eq!(code, 0, "{out}");
}

#[test]
fn info_shows_training_metadata_of_every_shipped_model() {
    for fold in ["general", "eth", "hotel", "univ", "zara1", "zara2"] {
        let name = if fold == "general" {
            "visionnet-compact.safetensors".to_string()
        } else {
            format!("visionnet-compact-{fold}.safetensors")
        };
        let (code, out, err) = run(bin()
            .args(["info", "--json"])
            .arg(repo().join("weights").join(&name)));
        assert_eq!(code, 0, "{name}: {err}");
        let v: serde_json::Value = serde_json::from_str(&out).unwrap();
        let training = &v["training"];
        assert_eq!(training["trained"], true, "{name}");
        assert_eq!(training["fold"], fold, "{name}");
        assert_eq!(training["dataset"], "eth_ucy", "{name}");
        assert!(training["epochs"].as_f64().unwrap() > 0.0, "{name}");
        assert!(training["val_ade"].as_f64().is_some(), "{name}");
    }
}

#[test]
fn help_documents_exit_codes_and_built_in_weights() {
    let (code, out, _) = run(bin().args(["predict", "--help"]));
    assert_eq!(code, 0);
    assert!(
        out.contains("Exit codes") && out.contains("training metadata"),
        "{out}"
    );
}

/// `visionnet info` prints the kernel plan: every conv and transposed conv of the built-in
/// model with its input on the 64-cell grid and its algorithm, the portable rows only at the
/// portable level (on aarch64 with the Winograd forms, on NEON), and the level's own rows
/// above it.
#[test]
fn info_prints_the_kernel_plan_of_each_level() {
    let plan = |isa: &str| {
        let (code, out, err) = run(bin().args(["info", "--json"]).env("VISIONNET_ISA", isa));
        assert_eq!(code, 0, "{err}");
        let v: serde_json::Value = serde_json::from_str(&out).unwrap();
        (
            v["kernels"]["level"].clone(),
            v["kernels"]["plan"].as_array().unwrap().clone(),
        )
    };
    let (_, portable) = plan("portable");
    // 22 layers in the interaction network (the three K-nets' linear layers among them), 20
    // in the prediction network (compact).
    assert_eq!(portable.len(), 42);
    let row = |plan: &[serde_json::Value], layer: &str| {
        plan.iter()
            .find(|p| p["layer"] == layer)
            .unwrap_or_else(|| panic!("{layer} missing"))
            .clone()
    };
    let out = row(&portable, "prediction.decode_p.conv_out");
    assert_eq!(out["input"], serde_json::json!([64, 64]));
    // On aarch64 the portable level runs the Winograd forms on NEON; on x86-64 it has the
    // portable rows only.
    #[cfg(target_arch = "aarch64")]
    assert_eq!(out["algorithm"], "winograd F(4x4,3x3)");
    #[cfg(not(target_arch = "aarch64"))]
    assert_eq!(out["algorithm"], "im2col gemm");
    assert_eq!(row(&portable, "interaction.h")["algorithm"], "depthwise");
    assert_eq!(row(&portable, "interaction.k_b.fc")["algorithm"], "packed");
    assert_eq!(
        row(&portable, "prediction.decode_p.deconv1")["input"],
        serde_json::json!([8, 8])
    );
    for p in &portable {
        let a = p["algorithm"].as_str().unwrap();
        assert!(!a.contains("avx"), "{p}");
        #[cfg(not(target_arch = "aarch64"))]
        assert!(!a.contains("winograd"), "{p}");
    }
    // At AVX2 the Winograd forms, the direct AVX2 kernel where none takes the layer.
    let (level, avx2) = plan("avx2");
    if level == "avx2" {
        let algorithm = |layer: &str| row(&avx2, layer)["algorithm"].clone();
        assert_eq!(
            algorithm("prediction.decode_p.conv_out"),
            "winograd F(4x4,3x3)"
        );
        assert_eq!(
            algorithm("prediction.encode_c.stem_conv"),
            "winograd F(2x2,3x3) stride 2"
        );
        assert_eq!(algorithm("prediction.f_c.conv1"), "direct avx2");
        assert_eq!(algorithm("interaction.k_b.fc"), "packed avx2");
    }
    let (_, text_plan) = {
        let (code, out, err) = run(bin().arg("info").env("VISIONNET_ISA", "portable"));
        assert_eq!(code, 0, "{err}");
        ((), out)
    };
    assert!(
        text_plan.contains("kernel plan (at portable, on the 64-cell grid)"),
        "{text_plan}"
    );
    assert!(
        text_plan.contains("prediction.decode_p.conv_out"),
        "{text_plan}"
    );
}

#[test]
fn visionnet_isa_caps_the_kernel_level() {
    let level = |isa: Option<&str>| {
        let mut cmd = bin();
        cmd.args(["info", "--json"]);
        match isa {
            Some(v) => cmd.env("VISIONNET_ISA", v),
            None => cmd.env_remove("VISIONNET_ISA"),
        };
        let (code, out, err) = run(&mut cmd);
        assert_eq!(code, 0, "{err}");
        let v: serde_json::Value = serde_json::from_str(&out).unwrap();
        v["kernels"].clone()
    };
    let cpu = level(None)["cpu"].as_str().unwrap().to_string();
    assert_eq!(level(None)["level"], cpu.as_str());
    assert_eq!(level(Some("portable"))["level"], "portable");
    assert_eq!(level(Some("portable"))["requested"], "portable");
    // Never above the CPU's level.
    let top = level(Some("avx512"));
    assert_eq!(top["level"], cpu.as_str());
    let (code, _, err) = run(bin().arg("info").env("VISIONNET_ISA", "sse9"));
    assert_eq!(code, 2);
    assert!(err.contains("VISIONNET_ISA=sse9: not a level"), "{err}");
}
