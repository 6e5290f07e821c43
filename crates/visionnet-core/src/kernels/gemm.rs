//! Single-precision GEMM of the convolution and transposed-convolution GEMM paths (im2col and
//! its transpose): a thin wrapper over the `gemm` crate (run on the calling thread; callers
//! parallelise over images or tiles with rayon). The crate picks its micro-kernels from the
//! CPU (AVX-512, FMA or scalar) whatever `VISIONNET_ISA` says, so the plan gives these paths
//! only to layers no level's own kernels take.
//!
//! Shapes: `c[m x n] = a[m x k] · b[k x n]` (+ the old `c` when accumulating), row-major with
//! leading dimensions, or arbitrary row/column strides through [`sgemm_raw`].

/// `c[m×n]` (row-major, leading dim `ldc`) = `a[m×k]` (`lda`) · `b[k×n]` (`ldb`), plus the
/// old `c` when `accumulate`.
///
/// # Panics
/// When a slice is too short for its dimensions and leading dimension (a programming error,
/// never a user-input one: the layers check shapes before calling).
#[allow(clippy::too_many_arguments)]
pub fn sgemm(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    lda: usize,
    b: &[f32],
    ldb: usize,
    c: &mut [f32],
    ldc: usize,
    accumulate: bool,
) {
    let need = |rows: usize, cols: usize, ld: usize| {
        if rows == 0 || cols == 0 {
            0
        } else {
            (rows - 1) * ld + cols
        }
    };
    assert!(lda >= k || m <= 1, "sgemm: lda {lda} < k {k}");
    assert!(ldb >= n || k <= 1, "sgemm: ldb {ldb} < n {n}");
    assert!(ldc >= n || m <= 1, "sgemm: ldc {ldc} < n {n}");
    assert!(a.len() >= need(m, k, lda), "sgemm: a too short");
    assert!(b.len() >= need(k, n, ldb), "sgemm: b too short");
    assert!(c.len() >= need(m, n, ldc), "sgemm: c too short");
    // SAFETY: the asserts above keep every access inside the three slices.
    unsafe {
        sgemm_raw(
            m,
            n,
            k,
            a.as_ptr(),
            lda as isize,
            1,
            b.as_ptr(),
            ldb as isize,
            1,
            c.as_mut_ptr(),
            ldc as isize,
            1,
            accumulate,
        );
    }
}

/// [`sgemm`] on raw pointers with explicit row (`*_rs`) and column (`*_cs`) strides, so that
/// a transposed operand or a strided tile of a larger output needs no copy.
///
/// # Safety
/// Every element `a[i*a_rs + p*a_cs]`, `b[p*b_rs + j*b_cs]`, `c[i*c_rs + j*c_cs]` for
/// `i < m`, `j < n`, `p < k` must be valid, and `c` must not alias `a` or `b` nor be written
/// concurrently by another thread.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn sgemm_raw(
    m: usize,
    n: usize,
    k: usize,
    a: *const f32,
    a_rs: isize,
    a_cs: isize,
    b: *const f32,
    b_rs: isize,
    b_cs: isize,
    c: *mut f32,
    c_rs: isize,
    c_cs: isize,
    accumulate: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for i in 0..m as isize {
                for j in 0..n as isize {
                    *c.offset(i * c_rs + j * c_cs) = 0.0;
                }
            }
        }
        return;
    }
    // The `gemm` crate computes dst = alpha * dst + beta * lhs · rhs (alpha and beta swapped
    // against BLAS); `read_dst = false` ignores the old dst entirely.
    gemm::gemm(
        m,
        n,
        k,
        c,
        c_cs,
        c_rs,
        accumulate,
        a,
        a_cs,
        a_rs,
        b,
        b_cs,
        b_rs,
        1.0f32,
        1.0f32,
        false,
        false,
        false,
        gemm::Parallelism::None,
    );
}
