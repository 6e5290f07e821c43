//! Parity of the CPU kernels (`visionnet_core::kernels`) with PyTorch.
//!
//! Reference numbers: `tests/fixtures/kernels.safetensors`, written by
//! `python3 training/make_kernel_fixtures.py` (seed 20240611, float32). A case `<kind>.<case>`
//! stores tensors `<kind>.<case>.<tensor>` and its parameters as JSON in the metadata under
//! `<kind>.<case>`.
//!
//! Tolerances (max absolute error): conv / transposed conv / linear / BN folding 1e-5 (their
//! outputs are O(1)-O(10) sums of up to a few hundred products, and the summation order
//! differs from PyTorch's; measured at most 1e-6); activations 1e-6 absolute plus 1e-6
//! relative; max over agents exact.

use std::collections::HashMap;

use anyhow::{anyhow, Context, Result};
use ndarray::{Array1, Array2, Array4, ArrayD, Axis, Ix1, Ix2, Ix4};
use safetensors::SafeTensors;
use serde_json::Value;
use visionnet_core::kernels::{
    fold_batchnorm, max_over_agents, relu, sgemm, sigmoid, sigmoid_into, Conv2d, ConvTranspose2d,
    Linear,
};

const FIXTURE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/fixtures/kernels.safetensors"
);
const TOL: f32 = 1e-5;

struct Fixture {
    tensors: HashMap<String, ArrayD<f32>>,
    meta: HashMap<String, String>,
}

impl Fixture {
    fn load() -> Result<Self> {
        let bytes = std::fs::read(FIXTURE).with_context(|| format!("reading {FIXTURE}"))?;
        let (_, metadata) = SafeTensors::read_metadata(&bytes)?;
        let meta = metadata.metadata().clone().unwrap_or_default();
        let st = SafeTensors::deserialize(&bytes)?;
        let mut tensors = HashMap::new();
        for name in st.names() {
            let view = st.tensor(name)?;
            let data: Vec<f32> = view
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            tensors.insert(
                name.to_string(),
                ArrayD::from_shape_vec(view.shape().to_vec(), data)?,
            );
        }
        Ok(Fixture { tensors, meta })
    }

    fn cases(&self, kind: &str) -> Vec<String> {
        let mut keys: Vec<String> = self
            .meta
            .keys()
            .filter(|k| k.starts_with(&format!("{kind}.")))
            .cloned()
            .collect();
        keys.sort();
        assert!(!keys.is_empty(), "no `{kind}` cases in the fixture");
        keys
    }

    fn params(&self, case: &str) -> Result<Value> {
        Ok(serde_json::from_str(
            self.meta
                .get(case)
                .ok_or_else(|| anyhow!("no metadata {case}"))?,
        )?)
    }

    fn param(&self, case: &str, key: &str) -> Result<usize> {
        self.params(case)?[key]
            .as_u64()
            .map(|v| v as usize)
            .ok_or_else(|| anyhow!("{case}: no {key}"))
    }

    fn get(&self, case: &str, tensor: &str) -> Option<ArrayD<f32>> {
        self.tensors.get(&format!("{case}.{tensor}")).cloned()
    }

    fn req(&self, case: &str, tensor: &str) -> Result<ArrayD<f32>> {
        self.get(case, tensor)
            .ok_or_else(|| anyhow!("missing tensor {case}.{tensor}"))
    }

    fn t4(&self, case: &str, tensor: &str) -> Result<Array4<f32>> {
        Ok(self.req(case, tensor)?.into_dimensionality::<Ix4>()?)
    }

    fn t2(&self, case: &str, tensor: &str) -> Result<Array2<f32>> {
        Ok(self.req(case, tensor)?.into_dimensionality::<Ix2>()?)
    }

    fn t1(&self, case: &str, tensor: &str) -> Result<Array1<f32>> {
        Ok(self.req(case, tensor)?.into_dimensionality::<Ix1>()?)
    }

    fn bias(&self, case: &str) -> Result<Option<Array1<f32>>> {
        Ok(match self.get(case, "bias") {
            Some(b) => Some(b.into_dimensionality::<Ix1>()?),
            None => None,
        })
    }
}

fn max_abs_diff<'a>(
    a: impl IntoIterator<Item = &'a f32>,
    b: impl IntoIterator<Item = &'a f32>,
) -> f32 {
    a.into_iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn assert_close(case: &str, got: &[usize], want: &[usize], err: f32, tol: f32) {
    assert_eq!(got, want, "{case}: output shape");
    assert!(err <= tol, "{case}: max abs err {err:e} > {tol:e}");
    eprintln!("{case}: max abs err {err:e}");
}

fn conv_from(fx: &Fixture, case: &str) -> Result<Conv2d> {
    Ok(Conv2d::new(
        case,
        fx.t4(case, "weight")?,
        fx.bias(case)?,
        fx.param(case, "stride")?,
        fx.param(case, "padding")?,
        fx.param(case, "groups")?,
    )?)
}

#[test]
fn conv2d_matches_pytorch() -> Result<()> {
    let fx = Fixture::load()?;
    for case in fx.cases("conv") {
        let conv = conv_from(&fx, &case)?;
        let want = fx.t4(&case, "output")?;
        let got = conv.forward(fx.t4(&case, "input")?.view())?;
        assert_close(
            &case,
            got.shape(),
            want.shape(),
            max_abs_diff(&got, &want),
            TOL,
        );
    }
    Ok(())
}

/// The BasicBlock's conv1 and its 1x1 stride-2 shortcut computed in one pass
/// (`Conv2d::forward_with_shortcut`; on these inputs the stride-2 Winograd form, the shortcut
/// from its input transform) match PyTorch's two convs, and conv1 there has the bits of
/// conv1 alone.
#[test]
fn conv_with_shortcut_matches_pytorch() -> Result<()> {
    let fx = Fixture::load()?;
    for case in fx.cases("shortcut") {
        let conv1 = Conv2d::new("conv1", fx.t4(&case, "weight")?, fx.bias(&case)?, 2, 1, 1)?;
        let shortcut = Conv2d::new(
            "shortcut",
            fx.t4(&case, "shortcut_weight")?,
            fx.get(&case, "shortcut_bias")
                .map(|b| b.into_dimensionality::<Ix1>())
                .transpose()?,
            2,
            0,
            1,
        )?;
        let x = fx.t4(&case, "input")?;
        let (y, s) = conv1.forward_with_shortcut(x.view(), true, &shortcut)?;
        let (want_y, want_s) = (fx.t4(&case, "output")?, fx.t4(&case, "shortcut_output")?);
        let conv_case = format!("{case} conv1");
        assert_close(
            &conv_case,
            y.shape(),
            want_y.shape(),
            max_abs_diff(&y, &want_y),
            TOL,
        );
        let sc_case = format!("{case} shortcut");
        assert_close(
            &sc_case,
            s.shape(),
            want_s.shape(),
            max_abs_diff(&s, &want_s),
            TOL,
        );
        let bits = |a: &Array4<f32>| a.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(
            bits(&y),
            bits(&conv1.forward_with(x.view(), true)?),
            "{case}"
        );
    }
    Ok(())
}

/// `Conv2d::forward_to` writes the bits `forward` returns into the caller's buffer, on every
/// path the conv fixtures take (Winograd forms writing there directly, the direct and GEMM
/// paths through their own array), and rejects a buffer of the wrong size, naming the layer.
#[test]
fn conv2d_forward_to_writes_what_forward_returns() -> Result<()> {
    let fx = Fixture::load()?;
    for case in fx.cases("conv") {
        let conv = conv_from(&fx, &case)?;
        let input = fx.t4(&case, "input")?;
        let want = conv.forward(input.view())?;
        let mut dst = vec![std::mem::MaybeUninit::<f32>::uninit(); want.len()];
        conv.forward_to(input.view(), false, &mut dst)?;
        // SAFETY: `forward_to` returned Ok, so it wrote every element.
        let got: Vec<f32> = dst.iter().map(|v| unsafe { v.assume_init() }).collect();
        assert!(
            got.iter()
                .zip(want.iter())
                .all(|(g, w)| g.to_bits() == w.to_bits()),
            "{case}: forward_to differs from forward"
        );
        let mut short = vec![std::mem::MaybeUninit::<f32>::uninit(); want.len() - 1];
        let err = conv
            .forward_to(input.view(), false, &mut short)
            .unwrap_err();
        assert!(err.to_string().contains(&case), "{case}: {err}");
    }
    Ok(())
}

#[test]
fn conv2d_accepts_non_contiguous_input() -> Result<()> {
    let fx = Fixture::load()?;
    let case = "conv.k3s1p1_bias";
    let conv = conv_from(&fx, case)?;
    let input = fx.t4(case, "input")?;
    // Same values through a transposed-then-transposed-back (non-standard-layout) view.
    let mut swapped = input
        .clone()
        .permuted_axes([0, 1, 3, 2])
        .as_standard_layout()
        .into_owned();
    swapped.swap_axes(2, 3);
    assert!(!swapped.is_standard_layout());
    let got = conv.forward(swapped.view())?;
    let want = fx.t4(case, "output")?;
    assert_close(
        case,
        got.shape(),
        want.shape(),
        max_abs_diff(&got, &want),
        TOL,
    );
    Ok(())
}

#[test]
fn conv_transpose2d_matches_pytorch() -> Result<()> {
    let fx = Fixture::load()?;
    for case in fx.cases("deconv") {
        let deconv = ConvTranspose2d::new(
            &case,
            fx.t4(&case, "weight")?,
            fx.bias(&case)?,
            fx.param(&case, "stride")?,
            fx.param(&case, "padding")?,
        )?;
        let input = fx.t4(&case, "input")?;
        let want = fx.t4(&case, "output")?;
        let got = deconv.forward(input.view())?;
        assert_close(
            &case,
            got.shape(),
            want.shape(),
            max_abs_diff(&got, &want),
            TOL,
        );
        // `output_at`, the one-cell form the interaction network uses for `K_b`, at every
        // cell, to the same tolerance.
        let (_, cin, h, w) = input.dim();
        let x = input.as_slice().unwrap();
        let mut err = 0.0f32;
        for ((img, co, y, xo), &v) in want.indexed_iter() {
            let image = &x[img * cin * h * w..(img + 1) * cin * h * w];
            err = err.max((deconv.output_at(image, h, w, co, y, xo) - v).abs());
        }
        assert!(!want.is_empty(), "{case}: empty case");
        assert_close(
            &format!("{case} output_at"),
            want.shape(),
            want.shape(),
            err,
            TOL,
        );
        // `forward_image_into`, the one-image form the K-nets' last layers take, image by
        // image into a buffer of NaN (every output must be written), to the same tolerance.
        let (_, cout, ho, wo) = want.dim();
        let mut err = 0.0f32;
        for img in 0..input.dim().0 {
            let image = &x[img * cin * h * w..(img + 1) * cin * h * w];
            let mut out = vec![f32::NAN; cout * ho * wo];
            deconv.forward_image_into(image, h, w, false, &mut out)?;
            let want = want.slice(ndarray::s![img, .., .., ..]);
            for (&g, &e) in out.iter().zip(want.iter()) {
                err = err.max(if g.is_nan() {
                    f32::INFINITY
                } else {
                    (g - e).abs()
                });
            }
        }
        assert_close(
            &format!("{case} forward_image_into"),
            want.shape(),
            want.shape(),
            err,
            TOL,
        );
    }
    Ok(())
}

#[test]
fn linear_matches_pytorch() -> Result<()> {
    let fx = Fixture::load()?;
    for case in fx.cases("linear") {
        let linear = Linear::new(&case, fx.t2(&case, "weight")?, fx.bias(&case)?)?;
        let want = fx.t2(&case, "output")?;
        let got = linear.forward(fx.t2(&case, "input")?.view())?;
        assert_close(
            &case,
            got.shape(),
            want.shape(),
            max_abs_diff(&got, &want),
            TOL,
        );
    }
    Ok(())
}

#[test]
fn folded_batchnorm_matches_conv_then_bn() -> Result<()> {
    let fx = Fixture::load()?;
    for case in fx.cases("bn") {
        let eps = fx.params(&case)?["eps"]
            .as_f64()
            .ok_or_else(|| anyhow!("{case}: eps"))? as f32;
        let (w, b) = fold_batchnorm(
            &case,
            fx.t4(&case, "weight")?,
            fx.bias(&case)?,
            fx.t1(&case, "gamma")?.view(),
            fx.t1(&case, "beta")?.view(),
            fx.t1(&case, "mean")?.view(),
            fx.t1(&case, "var")?.view(),
            eps,
        )?;
        let conv = Conv2d::new(
            &case,
            w,
            Some(b),
            fx.param(&case, "stride")?,
            fx.param(&case, "padding")?,
            1,
        )?;
        let want = fx.t4(&case, "output")?;
        let got = conv.forward(fx.t4(&case, "input")?.view())?;
        assert_close(
            &case,
            got.shape(),
            want.shape(),
            max_abs_diff(&got, &want),
            TOL,
        );
    }
    Ok(())
}

#[test]
fn activations_match_pytorch() -> Result<()> {
    let fx = Fixture::load()?;
    let x = fx.t1("act.mixed", "input")?;
    type Activation = fn(&mut [f32]);
    let kernels: [(&str, Activation); 2] = [("sigmoid", sigmoid), ("relu", relu)];
    for (name, f) in kernels {
        let want = fx.t1("act.mixed", name)?;
        let mut got = x.to_vec();
        f(&mut got);
        for ((&g, &w), &xi) in got.iter().zip(&want).zip(&x) {
            assert!(g.is_finite(), "{name}({xi}) = {g}");
            assert!(
                (g - w).abs() <= 1e-6 + 1e-6 * w.abs(),
                "{name}({xi}): got {g:e}, torch {w:e}"
            );
        }
    }
    Ok(())
}

/// `sigmoid_into` gives `sigmoid`'s bits, over whole 16-lane blocks and the cells past them.
#[test]
fn sigmoid_into_equals_sigmoid_in_place() {
    let x: Vec<f32> = (0..1_037)
        .map(|i| ((i as f32) * 0.61).sin() * 40.0)
        .collect();
    let mut want = x.clone();
    sigmoid(&mut want);
    let mut dst = vec![std::mem::MaybeUninit::<f32>::uninit(); x.len()];
    sigmoid_into(&x, &mut dst);
    // SAFETY: `sigmoid_into` writes every element.
    let got: Vec<f32> = dst.iter().map(|v| unsafe { v.assume_init() }).collect();
    assert!(got
        .iter()
        .zip(&want)
        .all(|(g, w)| g.to_bits() == w.to_bits()));
}

#[test]
fn activations_on_long_slices_match_short_ones() {
    let x: Vec<f32> = (0..100_003)
        .map(|i| ((i as f32) * 0.37).sin() * 30.0)
        .collect();
    let kernels: [fn(&mut [f32]); 2] = [sigmoid, relu];
    for f in kernels {
        let mut long = x.clone();
        f(&mut long);
        for (i, chunk) in x.chunks(1000).enumerate() {
            let mut short = chunk.to_vec();
            f(&mut short);
            assert_eq!(&long[i * 1000..i * 1000 + chunk.len()], &short[..]);
        }
    }
}

#[test]
fn max_over_agents_matches_pytorch() -> Result<()> {
    let fx = Fixture::load()?;
    let case = "pool.fusion";
    let params = fx.params(case)?;
    let pair_target: Vec<usize> = params["pair_target"]
        .as_array()
        .ok_or_else(|| anyhow!("pair_target"))?
        .iter()
        .map(|v| {
            v.as_u64()
                .map(|v| v as usize)
                .ok_or_else(|| anyhow!("pair_target entry"))
        })
        .collect::<Result<_>>()?;
    let n_targets = fx.param(case, "n_targets")?;
    let got = max_over_agents(fx.t4(case, "maps")?.view(), &pair_target, n_targets)?;
    let want = fx.t4(case, "output")?;
    assert_close(
        case,
        got.shape(),
        want.shape(),
        max_abs_diff(&got, &want),
        0.0,
    );
    assert!(got
        .index_axis(ndarray::Axis(0), n_targets - 1)
        .iter()
        .all(|&v| v == 0.0));
    Ok(())
}

/// `Conv2d::forward_relu_max_onto`, one image at a time onto a target's map (Eq. 16 as each
/// pair's `Dr` is made), against `max_over_agents` of the ReLU'd conv of the target's images,
/// bit for bit: on the Winograd paths (64 x 64 with F(4x4, 3x3), 20 x 40 with F(2x2, 3x3), a NaN)
/// and the general one (16 x 16), continuing from zeros, image by image and two at once;
/// wrong sizes are errors naming the layer.
#[test]
fn conv_relu_max_onto_continues_the_max_over_agents() -> Result<()> {
    let conv = Conv2d::new(
        "c_p",
        arr4(15, (8, 8, 3, 3)),
        Some(Array1::from_vec(lcg(16, 8))),
        1,
        1,
        1,
    )?;
    for (n, (h, w)) in [(3, (64, 64)), (4, (20, 40)), (2, (16, 16))] {
        let mut x = arr4(17, (n, 8, h, w));
        x[[1, 2, 3, 4]] = f32::NAN;
        let maps = conv.forward_with(x.view(), true)?;
        let want = max_over_agents(maps.view(), &vec![0; n], 1)?;
        let want: Vec<u32> = want.iter().map(|v| v.to_bits()).collect();
        let flat = x.as_slice().unwrap();
        let image = 8 * h * w;
        let mut one_by_one = vec![0.0f32; 8 * h * w];
        for i in 0..n {
            let x_i = &flat[i * image..(i + 1) * image];
            conv.forward_relu_max_onto(x_i, h, w, &mut one_by_one)?;
        }
        let mut two_at_once = vec![0.0f32; 8 * h * w];
        conv.forward_relu_max_onto(&flat[..2 * image], h, w, &mut two_at_once)?;
        conv.forward_relu_max_onto(&flat[2 * image..], h, w, &mut two_at_once)?;
        for got in [&one_by_one, &two_at_once] {
            let got: Vec<u32> = got.iter().map(|v| v.to_bits()).collect();
            assert!(got == want, "{n} images of {h} x {w}");
        }
    }
    let x = vec![0.0f32; 8 * 64 * 64];
    let err = conv
        .forward_relu_max_onto(&x, 64, 64, &mut [0.0; 10])
        .unwrap_err()
        .to_string();
    assert!(err.contains("c_p"), "{err}");
    assert!(conv
        .forward_relu_max_onto(&x[1..], 64, 64, &mut vec![0.0; 8 * 64 * 64])
        .is_err());
    Ok(())
}

#[test]
fn max_over_agents_rejects_bad_indices() {
    let maps = Array4::<f32>::zeros((3, 1, 2, 2));
    assert!(
        max_over_agents(maps.view(), &[0, 1], 2).is_err(),
        "too few rows"
    );
    let err = max_over_agents(maps.view(), &[0, 1, 2], 2)
        .unwrap_err()
        .to_string();
    assert!(err.contains("pair_target"), "{err}");
}

#[test]
fn sgemm_matches_naive_and_accumulates() {
    let (m, n, k) = (7, 9, 5);
    let (lda, ldb, ldc) = (k + 2, n + 1, n + 3);
    let a: Vec<f32> = (0..m * lda).map(|i| (i as f32 * 0.13).sin()).collect();
    let b: Vec<f32> = (0..k * ldb).map(|i| (i as f32 * 0.29).cos()).collect();
    let mut c = vec![1.0f32; m * ldc];
    sgemm(m, n, k, &a, lda, &b, ldb, &mut c, ldc, true);
    for i in 0..m {
        for j in 0..ldc {
            let want = if j < n {
                1.0 + (0..k).map(|p| a[i * lda + p] * b[p * ldb + j]).sum::<f32>()
            } else {
                1.0 // padding columns untouched
            };
            assert!((c[i * ldc + j] - want).abs() < 1e-5, "c[{i},{j}]");
        }
    }
    let mut c2 = vec![f32::NAN; m * ldc];
    sgemm(m, n, k, &a, lda, &b, ldb, &mut c2, ldc, false);
    for i in 0..m {
        for j in 0..n {
            assert!((c2[i * ldc + j] + 1.0 - c[i * ldc + j]).abs() < 1e-5);
        }
    }
}

fn lcg(seed: u64, len: usize) -> Vec<f32> {
    let mut s = seed;
    (0..len)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

fn arr4(seed: u64, shape: (usize, usize, usize, usize)) -> Array4<f32> {
    Array4::from_shape_vec(shape, lcg(seed, shape.0 * shape.1 * shape.2 * shape.3)).unwrap()
}

#[test]
fn outputs_are_bit_identical_at_one_and_two_threads() -> Result<()> {
    let conv = Conv2d::new(
        "conv",
        arr4(1, (32, 16, 3, 3)),
        Some(Array1::from(lcg(2, 32))),
        1,
        1,
        1,
    )?;
    let conv_s2 = Conv2d::new("conv_s2", arr4(3, (16, 16, 3, 3)), None, 2, 1, 1)?;
    let pointwise = Conv2d::new("pointwise", arr4(4, (24, 16, 1, 1)), None, 1, 0, 1)?;
    let depthwise = Conv2d::new(
        "depthwise",
        arr4(5, (16, 1, 3, 3)),
        Some(Array1::from(lcg(6, 16))),
        1,
        1,
        16,
    )?;
    let deconv = ConvTranspose2d::new(
        "deconv",
        arr4(7, (16, 8, 4, 4)),
        Some(Array1::from(lcg(8, 8))),
        2,
        1,
    )?;
    let linear = Linear::new(
        "linear",
        Array2::from_shape_vec((300, 48), lcg(9, 300 * 48))?,
        Some(Array1::from(lcg(10, 300))),
    )?;
    let x = arr4(11, (3, 16, 40, 37));
    let rows = Array2::from_shape_vec((70, 48), lcg(12, 70 * 48))?;
    let maps = arr4(13, (9, 4, 10, 10));
    let pair_target = [0usize, 1, 2, 0, 1, 2, 0, 1, 2];
    let run = |threads: usize| -> Vec<Vec<f32>> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut act: Vec<f32> = lcg(14, 70_000).iter().map(|v| v * 40.0).collect();
            sigmoid(&mut act);
            vec![
                conv.forward(x.view()).unwrap().into_raw_vec_and_offset().0,
                conv_s2
                    .forward(x.view())
                    .unwrap()
                    .into_raw_vec_and_offset()
                    .0,
                pointwise
                    .forward(x.view())
                    .unwrap()
                    .into_raw_vec_and_offset()
                    .0,
                depthwise
                    .forward(x.view())
                    .unwrap()
                    .into_raw_vec_and_offset()
                    .0,
                deconv
                    .forward(x.view())
                    .unwrap()
                    .into_raw_vec_and_offset()
                    .0,
                linear
                    .forward(rows.view())
                    .unwrap()
                    .into_raw_vec_and_offset()
                    .0,
                max_over_agents(maps.view(), &pair_target, 3)
                    .unwrap()
                    .into_raw_vec_and_offset()
                    .0,
                act,
            ]
        })
    };
    let one = run(1);
    let two = run(2);
    for (i, (a, b)) in one.iter().zip(&two).enumerate() {
        let same = a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
        assert!(same, "kernel #{i} differs between 1 and 2 threads");
    }
    Ok(())
}

#[test]
fn wrong_shapes_are_errors_naming_the_layer() -> Result<()> {
    let conv = Conv2d::new("encoder.stem_conv", arr4(1, (8, 3, 3, 3)), None, 2, 1, 1)?;
    let err = conv
        .forward(arr4(2, (1, 4, 8, 8)).view())
        .unwrap_err()
        .to_string();
    assert!(err.contains("encoder.stem_conv"), "{err}");
    let err = conv
        .forward(arr4(2, (1, 3, 1, 0)).view())
        .unwrap_err()
        .to_string();
    assert!(err.contains("encoder.stem_conv"), "{err}");

    let deconv = ConvTranspose2d::new("decoder.deconv1", arr4(3, (4, 2, 4, 4)), None, 2, 1)?;
    let err = deconv
        .forward(arr4(4, (2, 5, 8, 8)).view())
        .unwrap_err()
        .to_string();
    assert!(err.contains("decoder.deconv1"), "{err}");

    let linear = Linear::new("k_b.fc", Array2::zeros((10, 48)), None)?;
    let err = linear
        .forward(Array2::zeros((3, 47)).view())
        .unwrap_err()
        .to_string();
    assert!(err.contains("k_b.fc"), "{err}");

    let bad_bias = Conv2d::new(
        "fc.conv1",
        arr4(5, (8, 3, 3, 3)),
        Some(Array1::zeros(7)),
        1,
        1,
        1,
    );
    assert!(bad_bias.unwrap_err().to_string().contains("fc.conv1.bias"));
    assert!(Conv2d::new("bad_groups", arr4(5, (9, 3, 3, 3)), None, 1, 1, 2).is_err());
    assert!(Conv2d::new("bad_stride", arr4(5, (8, 3, 3, 3)), None, 0, 1, 1).is_err());
    assert!(ConvTranspose2d::new(
        "deconv_bias",
        arr4(3, (4, 2, 4, 4)),
        Some(Array1::zeros(4)),
        2,
        1
    )
    .is_err());
    assert!(Linear::new("fc_bias", Array2::zeros((10, 48)), Some(Array1::zeros(48))).is_err());

    let ones = Array1::<f32>::ones(8);
    let err = fold_batchnorm(
        "encoder.stem_bn",
        arr4(6, (8, 3, 3, 3)),
        None,
        ones.view(),
        ones.view(),
        ones.view(),
        Array1::<f32>::ones(7).view(),
        1e-5,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("encoder.stem_bn.running_var"), "{err}");
    Ok(())
}

#[test]
fn empty_batches_give_empty_outputs() -> Result<()> {
    let conv = Conv2d::new("conv", arr4(1, (8, 3, 3, 3)), None, 1, 1, 1)?;
    assert_eq!(
        conv.forward(Array4::zeros((0, 3, 5, 5)).view())?.shape(),
        &[0, 8, 5, 5]
    );
    let deconv = ConvTranspose2d::new("deconv", arr4(3, (4, 2, 4, 4)), None, 2, 1)?;
    assert_eq!(
        deconv.forward(Array4::zeros((0, 4, 5, 5)).view())?.shape(),
        &[0, 2, 10, 10]
    );
    let linear = Linear::new("fc", Array2::zeros((10, 48)), None)?;
    assert_eq!(
        linear.forward(Array2::zeros((0, 48)).view())?.shape(),
        &[0, 10]
    );
    Ok(())
}

#[test]
fn flops_count_multiply_adds_twice() -> Result<()> {
    let conv = Conv2d::new("conv", arr4(1, (64, 32, 3, 3)), None, 2, 1, 1)?;
    assert_eq!(conv.flops(32, 32), 2 * 64 * 16 * 16 * 32 * 9);
    let depthwise = Conv2d::new("dw", arr4(1, (8, 1, 3, 3)), None, 1, 1, 8)?;
    assert_eq!(depthwise.flops(10, 10), 2 * 8 * 100 * 9);
    let deconv = ConvTranspose2d::new("deconv", arr4(3, (4, 2, 4, 4)), None, 2, 1)?;
    assert_eq!(deconv.flops(8, 8), 2 * 4 * 2 * 16 * 64);
    assert_eq!((conv.in_channels(), conv.out_channels()), (32, 64));
    assert_eq!((deconv.in_channels(), deconv.out_channels()), (4, 2));
    Ok(())
}

/// Throughput report, not a check: `cargo test -p visionnet-suite --test kernels --release
/// -- --ignored --nocapture throughput`.
#[test]
#[ignore]
fn throughput_report() -> Result<()> {
    use std::time::Instant;
    fn best_of(reps: usize, mut f: impl FnMut()) -> f64 {
        f();
        (0..reps)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64()
            })
            .fold(f64::INFINITY, f64::min)
    }
    let n = 512;
    let a = lcg(1, n * n);
    let b = lcg(2, n * n);
    let mut c = vec![0.0f32; n * n];
    let secs = best_of(10, || sgemm(n, n, n, &a, n, &b, n, &mut c, n, false));
    eprintln!(
        "sgemm 512^3, 1 thread: {:.1} GFLOP/s",
        2.0 * (n * n * n) as f64 / secs / 1e9
    );

    let cases: [(&str, usize, usize, usize, usize, usize); 4] = [
        ("conv3x3 64->64 32x32 N=10", 10, 64, 64, 32, 1),
        ("conv3x3 128->128 16x16 N=10", 10, 128, 128, 16, 1),
        ("conv3x3 s2 32->64 64x64 N=10", 10, 32, 64, 64, 2),
        ("conv3x3 8->16 128x128 N=1", 1, 8, 16, 128, 1),
    ];
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()?;
        for (label, batch, cin, cout, hw, stride) in cases {
            let conv = Conv2d::new(
                label,
                arr4(3, (cout, cin, 3, 3)),
                Some(Array1::zeros(cout)),
                stride,
                1,
                1,
            )?;
            let x = arr4(4, (batch, cin, hw, hw));
            let secs = pool.install(|| best_of(5, || drop(conv.forward(x.view()).unwrap())));
            let gflops = conv.flops(hw, hw) as f64 * batch as f64 / secs / 1e9;
            eprintln!(
                "{label}, {threads} thread(s): {:.2} ms, {gflops:.1} GFLOP/s",
                secs * 1e3
            );
        }
        let deconv =
            ConvTranspose2d::new("deconv 64->32 16x16", arr4(5, (64, 32, 4, 4)), None, 2, 1)?;
        let x = arr4(6, (10, 64, 16, 16));
        let secs = pool.install(|| best_of(5, || drop(deconv.forward(x.view()).unwrap())));
        let gflops = deconv.flops(16, 16) as f64 * 10.0 / secs / 1e9;
        eprintln!(
            "convT4x4s2 64->32 16x16 N=10, {threads} thread(s): {:.2} ms, {gflops:.1} GFLOP/s",
            secs * 1e3
        );
    }
    Ok(())
}

/// The same-size depthwise path (whole 16-lane blocks and the scalar tail, `w = 37`) against
/// a naive loop that adds the bias, then the taps in `ky, kx` order, skipping those outside
/// the image: the same sums in the same order, so equal to the bit; and the form that takes
/// its rows from a producer equal to the one that reads them from memory.
#[test]
fn same_size_depthwise_matches_a_naive_loop_and_its_producer_form() -> Result<()> {
    let (n, c, h, w) = (2, 5, 19, 37);
    let weight = arr4(21, (c, 1, 3, 3));
    let bias = lcg(22, c);
    let dw = Conv2d::new(
        "dw",
        weight.clone(),
        Some(Array1::from(bias.clone())),
        1,
        1,
        c,
    )?;
    assert!(dw.is_same_size_depthwise());
    let x = arr4(23, (n, c, h, w));
    let got = dw.forward(x.view())?;
    let mut want = Array4::<f32>::zeros((n, c, h, w));
    for ((i, ch, y, xx), out) in want.indexed_iter_mut() {
        let mut acc = bias[ch];
        for ky in 0..3 {
            for kx in 0..3 {
                let (iy, ix) = (y as isize + ky as isize - 1, xx as isize + kx as isize - 1);
                if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < w {
                    acc += weight[[ch, 0, ky, kx]] * x[[i, ch, iy as usize, ix as usize]];
                }
            }
        }
        *out = acc;
    }
    assert_eq!(got, want);
    // One image on the calling thread, into a caller's buffer (and its scratch reused
    // across images): the same bits.
    let one_image = |i: usize, pad: &mut Vec<f32>| -> Result<Vec<f32>> {
        let mut one = vec![std::mem::MaybeUninit::new(f32::NAN); c * h * w];
        dw.depthwise_planes_into(h, w, &mut one, pad, |ch, y, row| {
            for (xx, v) in row.iter_mut().enumerate() {
                *v = x[[i, ch, y, xx]];
            }
            Ok(())
        })?;
        // SAFETY: initialised above (and overwritten by the pass).
        Ok(one
            .into_iter()
            .map(|v| unsafe { v.assume_init() })
            .collect())
    };
    let image_of = |i: usize| -> Vec<f32> { want.index_axis(Axis(0), i).iter().copied().collect() };
    let mut pad = Vec::new();
    for i in 0..n {
        assert_eq!(one_image(i, &mut pad)?, image_of(i), "image {i}");
    }
    // A scratch left by another geometry of the same size (border cells stale) is re-zeroed.
    let mut stale = vec![f32::NAN; (h + 2) * (w + 2)];
    assert_eq!(one_image(0, &mut stale)?, image_of(0), "stale scratch");
    // The first error of `fill` ends the pass and is the pass's error.
    let mut out = vec![std::mem::MaybeUninit::new(0.0f32); c * h * w];
    let err = dw
        .depthwise_planes_into(h, w, &mut out, &mut pad, |ch, y, _| {
            if ch == 1 && y == 2 {
                Err(visionnet_core::error::Error::invalid(
                    "fill",
                    "row 2 of plane 1",
                ))
            } else {
                Ok(())
            }
        })
        .unwrap_err();
    assert!(err.to_string().contains("row 2 of plane 1"), "{err}");
    let mut short = vec![std::mem::MaybeUninit::new(0.0f32); c * h * w - 1];
    assert!(dw
        .depthwise_planes_into(h, w, &mut short, &mut pad, |_, _, _| Ok(()))
        .is_err());
    let strided = Conv2d::new("dw_s2", weight, None, 2, 1, c)?;
    assert!(!strided.is_same_size_depthwise());
    let mut out = vec![std::mem::MaybeUninit::new(0.0f32); c * h * w];
    assert!(strided
        .depthwise_planes_into(h, w, &mut out, &mut pad, |_, _, _| Ok(()))
        .is_err());
    Ok(())
}

/// `ConvTranspose2d::forward_image_into` (one image, the calling thread, a caller's buffer)
/// equals the batched forward to the bit: on the direct sub-pixel path (the K-nets' last
/// layer, 4 -> 8), the Winograd one (32 -> 64) and the general GEMM + col2im one (stride 3);
/// wrong lengths are errors naming the layer.
#[test]
fn deconv_one_image_into_a_buffer_equals_the_batched_forward() -> Result<()> {
    for (name, (cin, cout, k, stride, padding), (h, w)) in [
        ("k_n.deconv2", (4, 8, 4, 2, 1), (32, 32)),
        ("decode.deconv3", (32, 64, 4, 2, 1), (32, 32)),
        ("general", (3, 5, 3, 3, 0), (7, 9)),
    ] {
        let deconv = ConvTranspose2d::new(
            name,
            arr4(31, (cin, cout, k, k)),
            Some(Array1::from(lcg(32, cout))),
            stride,
            padding,
        )?;
        let x = arr4(33, (3, cin, h, w));
        for relu in [false, true] {
            let want = deconv.forward_with(x.view(), relu)?;
            let (_, _, ho, wo) = want.dim();
            let mut out = vec![f32::NAN; cout * ho * wo];
            for i in 0..3 {
                let image: Vec<f32> = x.index_axis(Axis(0), i).iter().copied().collect();
                deconv.forward_image_into(&image, h, w, relu, &mut out)?;
                let want_i: Vec<f32> = want.index_axis(Axis(0), i).iter().copied().collect();
                assert_eq!(out, want_i, "{name}, image {i}, relu {relu}");
            }
        }
        let image = vec![0.0f32; cin * h * w];
        let mut short = vec![0.0f32; 1];
        let err = deconv
            .forward_image_into(&image, h, w, false, &mut short)
            .unwrap_err();
        assert!(err.to_string().contains(name), "{err}");
        assert!(deconv
            .forward_image_into(&image[1..], h, w, false, &mut short)
            .is_err());
    }
    Ok(())
}

/// The BasicBlock's conv1 and 1x1 shortcut computed in one pass over the packed input of the
/// direct kernels (`Conv2d::forward_with_shortcut`) give the bits of the two layers run one
/// after the other, on outputs 8, 16, 19 and 32 wide (the stacked, masked-tail and
/// two-register tiles), with and without the shortcut's bias, and on inputs too narrow for
/// the direct path. (The stride-2 Winograd form's pass, whose shortcut sums in another
/// order, is checked against PyTorch: `conv_with_shortcut_matches_pytorch`.)
#[test]
fn conv_with_shortcut_equals_the_two_convs() -> Result<()> {
    for (i, &(n, cin, cout, h, w, bias)) in [
        (2, 16, 32, 16, 16, true),
        (1, 12, 20, 31, 32, true),
        (2, 5, 14, 21, 37, false),
        (1, 8, 24, 20, 64, true),
        (3, 4, 6, 9, 10, true),
    ]
    .iter()
    .enumerate()
    {
        let seed = 100 * i as u64;
        let conv1 = Conv2d::new(
            "conv1",
            arr4(seed + 1, (cout, cin, 3, 3)),
            Some(Array1::from(lcg(seed + 2, cout))),
            2,
            1,
            1,
        )?;
        let shortcut = Conv2d::new(
            "shortcut",
            arr4(seed + 3, (cout, cin, 1, 1)),
            bias.then(|| Array1::from(lcg(seed + 4, cout))),
            2,
            0,
            1,
        )?;
        let x = arr4(seed + 5, (n, cin, h, w));
        let (y, s) = conv1.forward_with_shortcut(x.view(), true, &shortcut)?;
        let bits = |a: &Array4<f32>| a.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        let case = format!("{n}x{cin}x{h}x{w} -> {cout}");
        assert_eq!(
            bits(&y),
            bits(&conv1.forward_with(x.view(), true)?),
            "conv1, {case}"
        );
        assert_eq!(
            bits(&s),
            bits(&shortcut.forward(x.view())?),
            "shortcut, {case}"
        );
        assert!(y.iter().all(|&v| v >= 0.0), "conv1's ReLU, {case}");
        // An empty batch gives empty maps; an image of no rows is an error naming conv1.
        let (y, s) =
            conv1.forward_with_shortcut(arr4(0, (0, cin, h, w)).view(), true, &shortcut)?;
        assert_eq!((y.len(), s.len()), (0, 0), "empty batch, {case}");
        let err = conv1
            .forward_with_shortcut(arr4(0, (1, cin, 0, w)).view(), true, &shortcut)
            .expect_err("no rows");
        assert!(err.to_string().contains("conv1"), "{err}");
    }
    Ok(())
}
