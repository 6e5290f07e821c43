//! Network parity with the PyTorch reference.
//!
//! Fixtures: `tests/fixtures/network_<case>.{weights,case}.safetensors`, written by
//! `python3 training/make_network_fixtures.py` (seed 7; random init, BatchNorm with random
//! running statistics and affine parameters, eval mode). The weights go through the real
//! loader; the case file holds the inputs, `out.ogm` (Ô), `out.gdas` (D), `out.mask` (M_c)
//! and the four losses as PyTorch computed them.
//!
//! Tolerances: max abs error <= 1e-4 on every map, relative error <= 1e-5 on the losses
//! (1e-4 on `L_d`, a sum of products of three maps that is 1e-4 of the others' size).

use std::path::PathBuf;

use ndarray::{Array3, Array4, ArrayD, IxDyn};
use safetensors::{Dtype, SafeTensors};
use visionnet_core::inputs::{GroundTruth, NetworkInputs};
use visionnet_core::loss::losses;
use visionnet_core::model::VisionNet;
use visionnet_core::threads::build_pool;

const MAP_TOL: f32 = 1e-4;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

struct Case {
    bytes: Vec<u8>,
}

impl Case {
    fn load(tag: &str) -> Self {
        Self {
            bytes: std::fs::read(fixture(&format!("network_{tag}.case.safetensors"))).unwrap(),
        }
    }
    fn st(&self) -> SafeTensors<'_> {
        SafeTensors::deserialize(&self.bytes).unwrap()
    }
    fn has(&self, name: &str) -> bool {
        self.st().tensor(name).is_ok()
    }
    fn f32(&self, name: &str) -> ArrayD<f32> {
        let st = self.st();
        let t = st.tensor(name).unwrap();
        assert_eq!(t.dtype(), Dtype::F32, "{name}");
        let v: Vec<f32> = t
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect();
        ArrayD::from_shape_vec(IxDyn(t.shape()), v).unwrap()
    }
    fn index(&self, name: &str) -> Vec<usize> {
        let st = self.st();
        let t = st.tensor(name).unwrap();
        assert_eq!(t.dtype(), Dtype::I64, "{name}");
        t.data()
            .chunks_exact(8)
            .map(|b| i64::from_le_bytes(b.try_into().unwrap()) as usize)
            .collect()
    }
    fn losses(&self) -> serde_json::Value {
        let (_, meta) = SafeTensors::read_metadata(&self.bytes).unwrap();
        let text = meta.metadata().as_ref().unwrap()["losses"].clone();
        serde_json::from_str(&text).unwrap()
    }
    fn inputs(&self) -> NetworkInputs {
        NetworkInputs {
            ogm: self
                .f32("ogm")
                .into_dimensionality::<ndarray::Ix4>()
                .unwrap(),
            features: self
                .f32("features")
                .into_dimensionality::<ndarray::Ix3>()
                .unwrap(),
            basic_dis: self.f32("basic_dis").into_dimensionality().unwrap(),
            noise_dis: self.f32("noise_dis").into_dimensionality().unwrap(),
            pair_target: self.index("pair_target"),
            self_pair: self.index("self_pair"),
        }
    }
    fn truth(&self) -> GroundTruth {
        GroundTruth {
            ogm: self.f32("ogm_gt").into_dimensionality().unwrap(),
            valid: self
                .f32("valid")
                .into_dimensionality::<ndarray::Ix2>()
                .unwrap(),
            ogm_d: None,
        }
    }
}

fn max_abs_diff(a: &Array4<f32>, b: &ArrayD<f32>) -> f32 {
    assert_eq!(a.shape(), b.shape());
    a.iter()
        .zip(b.iter())
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn check_case(tag: &str) {
    let model =
        VisionNet::from_file(&fixture(&format!("network_{tag}.weights.safetensors"))).unwrap();
    let case = Case::load(tag);
    let inputs = case.inputs();
    let out = model.forward(&inputs).unwrap();

    let err = max_abs_diff(&out.ogm, &case.f32("out.ogm"));
    println!("{tag}: O_hat max abs err {err:.2e}");
    assert!(err <= MAP_TOL, "{tag}: O_hat max abs err {err}");
    if case.has("out.gdas") {
        let err = max_abs_diff(out.gdas.as_ref().unwrap(), &case.f32("out.gdas"));
        println!("{tag}: D max abs err {err:.2e}");
        assert!(err <= MAP_TOL, "{tag}: D max abs err {err}");
        let err = max_abs_diff(out.mask.as_ref().unwrap(), &case.f32("out.mask"));
        println!("{tag}: M_c max abs err {err:.2e}");
        assert!(err <= MAP_TOL, "{tag}: M_c max abs err {err}");
    } else {
        assert!(out.gdas.is_none() && out.mask.is_none());
    }

    let got = losses(model.config(), &out, &case.truth()).unwrap();
    let want = case.losses();
    for (name, value, tol) in [
        ("l_r", got.l_r, 1e-5),
        ("l_d", got.l_d, 1e-4),
        ("l", got.l, 1e-5),
        ("l_ce", got.l_ce, 1e-5),
        ("total", got.total, 1e-5),
    ] {
        let w: f64 = want[name].as_str().unwrap().parse().unwrap();
        let rel = if w == 0.0 {
            value.abs()
        } else {
            ((value - w) / w).abs()
        };
        println!("{tag}: {name} = {value:.8} (torch {w:.8}, rel err {rel:.1e})");
        assert!(rel <= tol, "{tag}: {name} rust {value} torch {w} rel {rel}");
    }
}

#[test]
fn compact_matches_pytorch() {
    check_case("compact");
}

#[test]
fn compact_basic_dis_only_matches_pytorch() {
    check_case("compact_use_noise_dis-False");
}

#[test]
fn compact_baseline_matches_pytorch() {
    check_case("compact_use_basic_dis-False_use_noise_dis-False");
}

/// The constant-velocity prior on the logits (config `cv_prior`, format_version 4): the
/// self pairs' positions are scaled so its centres fall inside the grid, and `L_ce` (305 nats
/// against random blobs) reads the prior's values far from its centres too.
#[test]
fn compact_with_the_cv_prior_matches_pytorch() {
    check_case("compact_cv_prior-0.1");
}

#[test]
fn paper_matches_pytorch() {
    check_case("paper");
}

#[test]
fn identical_at_one_and_two_threads() {
    let model = VisionNet::from_file(&fixture("network_compact.weights.safetensors")).unwrap();
    let inputs = Case::load("compact").inputs();
    let one = build_pool(Some(1))
        .unwrap()
        .install(|| model.forward(&inputs))
        .unwrap();
    let two = build_pool(Some(2))
        .unwrap()
        .install(|| model.forward(&inputs))
        .unwrap();
    assert_eq!(one.logits, two.logits);
    assert_eq!(one.gdas, two.gdas);
    assert_eq!(one.mask, two.mask);
}

#[test]
fn misshapen_inputs_are_errors() {
    let model = VisionNet::from_file(&fixture("network_compact.weights.safetensors")).unwrap();
    let mut inputs = Case::load("compact").inputs();
    inputs.features = Array3::zeros((1, 8, 6));
    let err = model.forward(&inputs).unwrap_err().to_string();
    assert!(err.contains("features"), "{err}");

    let mut inputs = Case::load("compact").inputs();
    inputs.ogm[[0, 0, 0, 0]] = f32::NAN;
    let err = model.forward(&inputs).unwrap_err().to_string();
    assert!(err.contains("ogm") && err.contains("NaN"), "{err}");

    // The rasters are checked inside Eq. 14's pass where it reads them, and upfront where a
    // model does not: the same error either way, naming the raster and the first index.
    for tag in [
        "compact",
        "compact_use_noise_dis-False",
        "compact_use_basic_dis-False_use_noise_dis-False",
    ] {
        let model =
            VisionNet::from_file(&fixture(&format!("network_{tag}.weights.safetensors"))).unwrap();
        let mut inputs = Case::load(tag).inputs();
        let p = inputs.num_pairs() - 1;
        inputs.basic_dis[[p, 7, 63, 63]] = f32::NAN;
        inputs.basic_dis[[p, 7, 63, 62]] = f32::INFINITY;
        let err = model.forward(&inputs).unwrap_err().to_string();
        let at = format!("(at index ({p}, 7, 63, 62))");
        assert!(
            err.contains("basic_dis") && err.contains(&at),
            "{tag}: {err}"
        );
        let mut inputs = Case::load(tag).inputs();
        inputs.noise_dis[[1, 0, 5, 3]] = f32::NEG_INFINITY;
        let err = model.forward(&inputs).unwrap_err().to_string();
        assert!(
            err.contains("noise_dis") && err.contains("(at index (1, 0, 5, 3))"),
            "{tag}: {err}"
        );
    }

    let mut inputs = Case::load("compact").inputs();
    inputs.self_pair[1] = 0;
    let err = model.forward(&inputs).unwrap_err().to_string();
    assert!(err.contains("self_pair"), "{err}");
}
