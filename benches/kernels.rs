//! Every kernel shape of the `compact` and `paper` presets (T_obs 8, T 12, C 16 / 32,
//! decoder widths 16-32-64, grid 64 / 128), batched as the engine batches them: 10 targets
//! per image batch, 64 pairs per K-net batch.
use std::hint::black_box;

use criterion::Criterion;
use ndarray::{Array1, Array2, Array4};
use visionnet_core::kernels::{max_over_agents, Conv2d, ConvTranspose2d, Linear};

const TARGETS: usize = 10;
const PAIRS: usize = 64;

fn fill(n: usize) -> Vec<f32> {
    (0..n)
        .map(|i| ((i * 37) % 101) as f32 / 101.0 - 0.3)
        .collect()
}

fn array4(shape: (usize, usize, usize, usize)) -> Array4<f32> {
    Array4::from_shape_vec(shape, fill(shape.0 * shape.1 * shape.2 * shape.3)).unwrap()
}

/// (cin, cout, kernel, stride, groups, input size, batch)
type ConvShape = (usize, usize, usize, usize, usize, usize, usize);

fn conv_shapes(g: usize, c: usize) -> Vec<ConvShape> {
    let (t, tf, tp) = (8, 12, 20);
    vec![
        // encoders
        (t, c, 3, 2, 1, g, TARGETS),
        (tf, c, 3, 2, 1, g, TARGETS),
        (c, 2 * c, 3, 2, 1, g / 2, TARGETS),
        (2 * c, 2 * c, 3, 1, 1, g / 4, TARGETS),
        (c, 2 * c, 1, 2, 1, g / 2, TARGETS),
        (2 * c, 4 * c, 3, 2, 1, g / 4, TARGETS),
        (4 * c, 4 * c, 3, 1, 1, g / 8, TARGETS),
        (2 * c, 4 * c, 1, 2, 1, g / 4, TARGETS),
        // decoder output, f_c, C_p, depthwise h
        (64, tf, 3, 1, 1, g, TARGETS),
        (t, tp, 3, 1, 1, g, TARGETS),
        (tp, tf, 3, 1, 1, g, TARGETS),
        (t, t, 3, 1, 1, g, PAIRS),
        (t, t, 3, 1, t, g, PAIRS),
    ]
}

/// (cin, cout, input size, batch)
fn deconv_shapes(g: usize, c: usize) -> Vec<(usize, usize, usize, usize)> {
    let t = 8;
    vec![
        (4 * c, 16, g / 8, TARGETS),
        (8 * c, 16, g / 8, TARGETS),
        (16, 32, g / 4, TARGETS),
        (32, 64, g / 2, TARGETS),
        (2 * t, t / 2, g / 4, PAIRS),
        (t / 2, t, g / 2, PAIRS),
    ]
}

pub fn bench(c: &mut Criterion) {
    let mut seen = std::collections::HashSet::new();
    for (g, width) in [(64, 16), (128, 32)] {
        for (cin, cout, k, s, groups, h, n) in conv_shapes(g, width) {
            let name = if groups > 1 {
                format!("depthwise_c{cin}_h{h}_k{k}_n{n}")
            } else {
                format!("conv2d_c{cin}_o{cout}_h{h}_k{k}_s{s}_n{n}")
            };
            if !seen.insert(name.clone()) {
                continue;
            }
            let pad = k / 2;
            let conv = Conv2d::new(
                &name,
                array4((cout, cin / groups, k, k)),
                Some(Array1::from_vec(fill(cout))),
                s,
                pad,
                groups,
            )
            .unwrap();
            let x = array4((n, cin, h, h));
            c.bench_function(&name, |b| {
                b.iter(|| black_box(conv.forward(black_box(x.view())).unwrap()))
            });
        }
        for (cin, cout, h, n) in deconv_shapes(g, width) {
            let name = format!("conv_transpose2d_c{cin}_o{cout}_h{h}_k4_s2_n{n}");
            if !seen.insert(name.clone()) {
                continue;
            }
            let deconv = ConvTranspose2d::new(
                &name,
                array4((cin, cout, 4, 4)),
                Some(Array1::from_vec(fill(cout))),
                2,
                1,
            )
            .unwrap();
            let x = array4((n, cin, h, h));
            c.bench_function(&name, |b| {
                b.iter(|| black_box(deconv.forward(black_box(x.view())).unwrap()))
            });
        }
        // K-net linear: 6 T_obs -> 2 T_obs (g/4)^2.
        let (fin, fout) = (48, 16 * (g / 4) * (g / 4));
        let name = format!("linear_i{fin}_o{fout}_n{PAIRS}");
        let linear = Linear::new(
            &name,
            Array2::from_shape_vec((fout, fin), fill(fout * fin)).unwrap(),
            Some(Array1::from_vec(fill(fout))),
        )
        .unwrap();
        let x = Array2::from_shape_vec((PAIRS, fin), fill(PAIRS * fin)).unwrap();
        c.bench_function(&name, |b| {
            b.iter(|| black_box(linear.forward(black_box(x.view())).unwrap()))
        });
        // Max fusion of Eq. 16: PAIRS pairs over TARGETS targets.
        let name = format!("max_fusion_p{PAIRS}_t{TARGETS}_c8_h{g}");
        let maps = array4((PAIRS, 8, g, g));
        let pair_target: Vec<usize> = (0..PAIRS).map(|p| p * TARGETS / PAIRS).collect();
        c.bench_function(&name, |b| {
            b.iter(|| {
                black_box(max_over_agents(black_box(maps.view()), &pair_target, TARGETS).unwrap())
            })
        });
    }
}
