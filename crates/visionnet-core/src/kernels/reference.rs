//! Test oracle of the kernels: the 3x3 convolution written out as sums in f64, which the
//! Winograd forms and the direct AVX2 kernel are checked against.

/// Conv(3, stride, 1) of `n` images `[cin, h, w]` (weight `[cout, cin, 3, 3]`), summed in f64.
pub(crate) fn conv3x3(
    x: &[f32],
    weight: &[f32],
    bias: &[f32],
    (n, cin, cout, h, w): (usize, usize, usize, usize, usize),
    stride: usize,
) -> Vec<f64> {
    let (ho, wo) = (h / stride, w / stride);
    let mut out = vec![0.0f64; n * cout * ho * wo];
    for i in 0..n {
        for co in 0..cout {
            for oy in 0..ho {
                for ox in 0..wo {
                    let mut acc = f64::from(bias[co]);
                    for ci in 0..cin {
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let iy = (oy * stride + ky) as isize - 1;
                                let ix = (ox * stride + kx) as isize - 1;
                                if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize {
                                    continue;
                                }
                                let xv = x[((i * cin + ci) * h + iy as usize) * w + ix as usize];
                                let wv = weight[((co * cin + ci) * 3 + ky) * 3 + kx];
                                acc += f64::from(xv) * f64::from(wv);
                            }
                        }
                    }
                    out[((i * cout + co) * ho + oy) * wo + ox] = acc;
                }
            }
        }
    }
    out
}
