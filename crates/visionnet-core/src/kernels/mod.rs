//! CPU kernels on ndarray, parallel with rayon: convolution (stride, padding, groups),
//! transposed convolution, linear, max over agents, activations, BatchNorm folding, and the
//! GEMM they share. Layouts follow PyTorch (NCHW; conv weight `[Cout, Cin/groups, kh, kw]`,
//! transposed-conv weight `[Cin, Cout/groups, kh, kw]`, linear weight `[out, in]`).
