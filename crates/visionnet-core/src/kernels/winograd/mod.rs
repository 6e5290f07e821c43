//! Winograd fast convolution for the dense layers (the decoders' and `C_p` at full
//! resolution, the encoders' stride-1 convs at `H/4` and `H/8`): this module is the driver
//! ([`forward`]: tasks, channel chunks, the multiply in the transform domain, where the
//! outputs go), written once over [`WinogradForm`], and each form a file of its own, [`f2`],
//! [`f4`], [`s2`] and [`subpixel`], with its packing and its implementation of the trait (its
//! sizes and its input and output transforms); what they share is in [`shared`], and no form
//! uses another.
//!
//! - F(2x2, 3x3) ([`f2`]) for the 3x3, stride-1, padding-1 convolutions with 8 or more input channels
//!   (the decoders' last layer, Conv 64 -> T, `C_p` of Eq. 16, Conv 8 -> 8 on every pair,
//!   and the encoders' BasicBlock convs, on images 8 or 16 wide too). Per 2x2 output tile,
//!   the 4x4 input patch `d` and the kernel `g` go to the transform domain, `V = Bᵀ d B` and
//!   `U = G g Gᵀ` (packed once at load), are multiplied there component by component and
//!   summed over input channels (16 small GEMMs, `[Cout x Cin] · [Cin x tiles]`), and come
//!   back as `Y = Aᵀ M A`: 16 multiply-adds per tile and channel pair instead of 36.
//! - F(2x2, 2x2) ([`subpixel`]) for each of the four sub-pixel convolutions of ConvTranspose(4, 2, 1) (the
//!   decoders' ConvT 32 -> 64, and their first ConvT on inputs 16 or 8 wide): 36
//!   multiply-adds per 2x2 input tile and channel pair instead of 64, the four parities
//!   sharing one input transform.
//! - F(2x2, 3x3) at stride 2 ([`s2`]) for the encoders' BasicBlock conv1,
//!   its 1x1 shortcut from the same transform ([`Shortcut`]); this module's driver and
//!   multiply run it.
//! - F(4x4, 3x3) ([`f4`]) in place of F(2x2, 3x3) on images whose sides are
//!   multiples of 4 and at least 64 wide; this module's driver and multiply run it.
//!
//! (Lavin and Gray, "Fast Algorithms for Convolutional Neural Networks", 2016.) The
//! transforms only add and subtract; `U` is computed in f64 and rounded once. Results differ
//! from the direct sums by rounding alone, checked against PyTorch in the kernel and network
//! parity tests.
//!
//! Each form is written once over the 16 lanes of [`lanes::Lanes`], one AVX-512 register or
//! two AVX2 registers on x86-64, four NEON registers on aarch64 (its portable level, NEON
//! being in the target's baseline), and runs at every level with the same arithmetic (so the
//! same bits).
//!
//! Vectorised over 16 tiles of a tile row: the four input columns of 16 consecutive tiles are
//! deinterleaved from the input rows in registers. Input channels go in chunks, so that their
//! `V` stays close while it is multiplied; two registers of tiles are multiplied together, so
//! that each weight loaded (a broadcast of `U`) serves 32 tiles; and each component goes
//! through all the output-channel blocks of one width before the next, so that its `V` is
//! read from L1 by all but the first block.

pub(crate) mod f2;
pub(crate) mod f4;
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
pub(crate) mod lanes;
pub(crate) mod s2;
pub(crate) mod shared;
pub(crate) mod subpixel;

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
use lanes::Lanes;
#[cfg(target_arch = "aarch64")]
use lanes::Neon;
#[cfg(target_arch = "x86_64")]
use lanes::{Avx2, Avx512};

use super::direct::channel_blocks;
use super::Isa;

/// [`Lanes::accumulate`] of level `L`, as a function the channel-block dispatch can name.
///
/// # Safety
/// As for [`Lanes::accumulate`].
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn accumulate<const CB: usize, const R: usize, L: Lanes>(
    blocks: usize,
    v: [*const f32; R],
    u: *const f32,
    cin: usize,
    ci0: usize,
    k: usize,
    m: [*mut f32; R],
    first: bool,
    vmap: &[usize],
) {
    L::accumulate::<CB, R>(blocks, v, u, cin, ci0, k, m, first, vmap)
}

/// [`accumulate`] for every channel block `(start, len)` of a layer ([`channel_blocks`]):
/// `u` the layer's packing for `vmap` (`vmap.len()` components), `chans` = `(cin, ci0, k)`
/// the chunk of input channels, `v` the chunk's transforms of `registers` (1 or 2) registers
/// `v_len` apart, `m` the blocks' `M` of each register, `m_len` apart. Consecutive blocks of
/// one width go through [`accumulate`] together, so that each component of `V` is
/// fetched once for them all (0.98 of the `paper` and `compact` forward passes at one
/// thread against one block after another, docs/DESIGN.md).
///
/// # Safety
/// As for [`accumulate`], for every block.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
#[allow(clippy::too_many_arguments)]
#[inline(always)]
unsafe fn accumulate_blocks<L: Lanes>(
    blocks: impl Iterator<Item = (usize, usize)>,
    u: *const f32,
    vmap: &[usize],
    (cin, ci0, k): (usize, usize, usize),
    v: *const f32,
    v_len: usize,
    m: *mut f32,
    m_len: usize,
    registers: usize,
) {
    use super::direct::dispatch_block;
    let products = vmap.len();
    let first = ci0 == 0;
    // The blocks of a run of one width through [`accumulate`] together (`channel_blocks`
    // gives at most two runs, the wider blocks first). (A loop, not a closure, around the
    // vector code: a closure is not compiled for the level's frame unless inlined there.)
    let mut runs = [(0usize, 0usize, 0usize); 2];
    let mut n_runs = 0usize;
    for (start, cb) in blocks {
        if let Some((first_start, width, count)) = n_runs.checked_sub(1).map(|i| &mut runs[i]) {
            if *width == cb && *first_start + *width * *count == start {
                *count += 1;
                continue;
            }
        }
        assert!(
            n_runs < runs.len(),
            "channel blocks come in at most two widths"
        );
        runs[n_runs] = (start, cb, 1);
        n_runs += 1;
    }
    for &(start, cb, count) in &runs[..n_runs] {
        let u = u.add(start * cin * products);
        let mb = m.add(start * products * 16);
        if registers == 2 {
            let (v1, m1) = (v.add(v_len), mb.add(m_len));
            dispatch_block!(
                cb,
                accumulate::<_, 2, L>(count, [v, v1], u, cin, ci0, k, [mb, m1], first, vmap)
            );
        } else {
            dispatch_block!(
                cb,
                accumulate::<_, 1, L>(count, [v], u, cin, ci0, k, [mb], first, vmap)
            );
        }
    }
}

/// Which Winograd form [`forward`] runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Form {
    /// F(2x2, 3x3) for Conv(3, 1, 1): output `[Cout, h, w]`.
    Conv3x3,
    /// F(4x4, 3x3) for Conv(3, 1, 1) ([`f4`]), on the images it
    /// [`takes`](f4::takes): output `[Cout, h, w]`.
    Conv3x3F4,
    /// F(2x2, 2x2) for the four sub-pixel convolutions of ConvTranspose(4, 2, 1): output
    /// `[Cout, 2h, 2w]`.
    Subpixel,
    /// F(2x2, 3x3) at stride 2 for Conv(3, 2, 1) ([`s2`]), on the images it
    /// [`takes`](s2::takes): output `[Cout, h / 2, w / 2]`.
    Conv3x3S2,
}

/// What differs from one Winograd form to the next, for the driver ([`forward`]): its sizes,
/// the images it takes, and its input and output transforms over the 16 lanes of a level.
/// Each form's file implements it on a unit struct (the narrow layouts of F(2x2, 3x3) and the
/// sub-pixel form as structs of their own, generic over the width), and [`forward`] picks the
/// struct for its [`Form`] once, so that the driver and the form's transforms are compiled
/// together, for each form and level.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
pub(crate) trait WinogradForm {
    /// Transformed input components per tile (of `V`, per channel and register).
    const INPUTS: usize;
    /// The component of `V` that each component of `U` and `M` takes (`VMAP.len()` products
    /// per tile and channel pair).
    const VMAP: &'static [usize];
    /// Input rows (and columns) from one tile to the next.
    const TILE: usize;
    /// Whether it takes [`Destination::MaxOnto`]'s running max (at one tile row a register).
    const RUNNING_MAX: bool = false;
    /// Whether it computes a [`Shortcut`] beside.
    const SHORTCUT: bool = false;

    /// Whether [`forward`] runs it on an `h x w` image of `cin` channels (one its layouts
    /// cover).
    fn fits(h: usize, w: usize, cin: usize) -> bool;
    /// Tile rows per register on a `w`-wide image it fits.
    fn stacked(_w: usize) -> usize {
        1
    }
    /// Input channels per chunk on a `w`-wide image.
    fn chunk(w: usize) -> usize;
    /// Output values of a plane of an `h x w` input.
    fn out_plane(h: usize, w: usize) -> usize;

    /// `V` of the 16 tiles of register `at`, input channels `channels`, into `v` as
    /// `[component][k][16]` (`k = channels.len()`, [`INPUTS`] components); `x` is one image
    /// `[Cin, h, w]`.
    ///
    /// # Safety
    /// The features of `L`'s level must be available; the image must be one the form fits,
    /// `x` must hold `cin * h * w` floats and `v` `INPUTS * k * 16`.
    ///
    /// [`INPUTS`]: WinogradForm::INPUTS
    unsafe fn input_transform<L: Lanes>(x: *const f32, at: Register, channels: Chans, v: *mut f32);

    /// `Y = Aᵀ M A + bias` of register `at` for the channel block of width `CB`, from its `m`
    /// ([`accumulate`], `[component][CB][16]`), into the block's outputs `to`.
    ///
    /// # Safety
    /// The features of `L`'s level must be available; `to` as [`BlockOutputs`] says, for the
    /// register's output rows.
    unsafe fn output_transform<const CB: usize, L: Lanes>(
        m: *const f32,
        to: BlockOutputs,
        at: Register,
    );
}

/// One channel block's outputs, for [`WinogradForm::output_transform`]: `Y` plus the block's
/// `CB` biases at `bias`, through a ReLU when `relu`, stored in the block's planes at `out`
/// ([`WinogradForm::out_plane`] apart; the register's outputs inside them, written by no other
/// thread); with `max` (only where [`WinogradForm::RUNNING_MAX`], at one tile row a register)
/// each output becomes the running max of its present value (initialised) and `Y`.
#[derive(Clone, Copy)]
pub(crate) struct BlockOutputs {
    pub bias: *const f32,
    pub out: *mut f32,
    pub relu: bool,
    pub max: bool,
}

/// A range of input channels.
pub(crate) type Chans = std::ops::Range<usize>;

/// The 16 tiles of one register, in an `h x w` input: from tile `tx0` of tile row `ty` on,
/// `tiles` of them inside the image; or, on a stacked layout ([`WinogradForm::stacked`]),
/// the tiles of the tile rows from `ty` (`tx0` 0, `tiles` 16).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Register {
    pub h: usize,
    pub w: usize,
    pub ty: usize,
    pub tx0: usize,
    pub tiles: usize,
}

/// [`WinogradForm::output_transform`] of form `F`, as a function the channel-block dispatch
/// can name.
///
/// # Safety
/// As for [`WinogradForm::output_transform`].
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
#[inline(always)]
unsafe fn output_transform<const CB: usize, F: WinogradForm, L: Lanes>(
    m: *const f32,
    to: BlockOutputs,
    at: Register,
) {
    F::output_transform::<CB, L>(m, to, at)
}

/// Where [`forward`] puts each image's output.
#[derive(Clone, Copy, Debug)]
pub(crate) enum Destination {
    /// Image `i`'s output is output `i`.
    Each,
    /// As [`Destination::Each`], written into the caller's `len` floats at `dst` (every one
    /// written; the returned vector is then empty); `len` must be the outputs' size.
    EachInto { dst: *mut f32, len: usize },
    /// Eq. 16's fusion, one output: the running max, in image order, of the caller's `len`
    /// floats at `dst` (initialised) and the ReLU'd outputs of every image, left at `dst`
    /// (the returned vector is then empty), without the per-image maps; `len` must be one
    /// output's size, and the form one the plan lets take it
    /// ([`super::plan::takes_running_max`]).
    MaxOnto { dst: *mut f32, len: usize },
}

/// The BasicBlock's 1x1, stride-2 shortcut, computed by [`forward`] of
/// [`Form::Conv3x3S2`] beside the block's first conv from the same input transform: its
/// inputs `x[2 oy][2 ox]` are components `(0, 0)`, `(0, 1)`, `(1, 0)`, `(1, 1)` of the 2x2
/// tile's `V`, so it costs four multiply-adds per tile and channel pair and no pass of its
/// own over the input.
#[derive(Clone, Copy)]
pub(crate) struct Shortcut<'a> {
    /// Weights from [`s2::pack_shortcut`].
    pub packed: &'a [f32],
    /// `cout` biases.
    pub bias: &'a [f32],
    pub cout: usize,
    /// The shortcut's `n * cout * (h / 2) * (w / 2)` outputs, every one written.
    pub dst: super::SharedMut,
}

/// Input rows per task (8 tile rows).
const BAND_ROWS: usize = 16;

/// Narrowest (even) image [`forward`] takes: 16 tiles of 2 columns per register.
pub(crate) const MIN_WIDTH: usize = 32;

/// Runs `form` on `n` images `x` `[n, cin, h, w]` with the weights `packed` by
/// [`f2::pack_winograd`], [`f4::pack`], [`s2::pack`] or
/// [`subpixel::pack_subpixel_winograd`]: one task per (image, band of
/// [`BAND_ROWS`] input rows); per register of 16 tiles (of a tile row, or of `32 / w` tile
/// rows of a narrow image, or F(4x4, 3x3)'s [`shared::stacked`] rows) and chunk
/// of input channels, one input transform shared by every channel block, and the registers
/// of a band multiplied two at a time ([`accumulate`]; where a band is one register,
/// [`Destination::Each`] runs two images a task for it). [`Destination::MaxOnto`] runs one task per
/// band, every image in turn onto the caller's map.
///
/// The kernel plan ([`super::plan`]) chooses the form for the image, so the image is one
/// the form takes: even sides and `w >= MIN_WIDTH`, or 8 or 16 wide for F(2x2, 3x3) and the
/// sub-pixel form, what [`f4::takes`] or [`s2::fits`] for
/// theirs; the shortcut only beside the stride-2 form into [`Destination::Each`]. A call outside
/// them panics (the tiles would read and write outside the images).
///
/// The form (and on 8- and 16-wide images, its narrow layout) is chosen here, once: the
/// rest of the driver ([`run`]) is compiled for each [`WinogradForm`].
///
/// The tasks run at `level`, AVX-512 or AVX2 on x86-64, the portable level (NEON) on aarch64
/// ([`lanes`]); all give the same bits.
///
/// # Safety
/// The CPU must have `level`, AVX2 or AVX-512 on x86-64 (on aarch64 the portable level); `x` must hold `n * cin * h * w` floats,
/// `packed` the packing of `form` for `cin` and `cout`, `bias` (if any) `cout` values.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn forward(
    level: Isa,
    form: Form,
    packed: &[f32],
    bias: Option<&[f32]>,
    x: &[f32],
    n: usize,
    cin: usize,
    cout: usize,
    h: usize,
    w: usize,
    relu: bool,
    outputs: Destination,
    shortcut: Option<Shortcut>,
) -> Vec<f32> {
    let run = match (form, w) {
        (Form::Conv3x3, 8) => run::<f2::F2Narrow<8>>,
        (Form::Conv3x3, 16) => run::<f2::F2Narrow<16>>,
        (Form::Conv3x3, _) => run::<f2::F2>,
        (Form::Conv3x3F4, _) => run::<f4::F4>,
        (Form::Subpixel, 8) => run::<subpixel::SubpixelNarrow<8>>,
        (Form::Subpixel, 16) => run::<subpixel::SubpixelNarrow<16>>,
        (Form::Subpixel, _) => run::<subpixel::Subpixel>,
        (Form::Conv3x3S2, _) => run::<s2::S2>,
    };
    run(
        level, form, packed, bias, x, n, cin, cout, h, w, relu, outputs, shortcut,
    )
}

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
thread_local! {
    /// `V` of one channel chunk, `M` of every channel block, and the shortcut's `M`.
    static TRANSFORMED: std::cell::RefCell<Buffers> =
        const { std::cell::RefCell::new((Vec::new(), Vec::new(), Vec::new())) };
}

/// [`forward`] of form `F` (`form` its name in the panics).
///
/// # Safety
/// As for [`forward`].
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
#[allow(clippy::too_many_arguments)]
unsafe fn run<F: WinogradForm>(
    level: Isa,
    form: Form,
    packed: &[f32],
    bias: Option<&[f32]>,
    x: &[f32],
    n: usize,
    cin: usize,
    cout: usize,
    h: usize,
    w: usize,
    relu: bool,
    outputs: Destination,
    shortcut: Option<Shortcut>,
) -> Vec<f32> {
    assert!(
        F::fits(h, w, cin),
        "{form:?} does not take a {h}x{w} image of {cin} channels"
    );
    assert!(
        shortcut.is_none() || (F::SHORTCUT && matches!(outputs, Destination::Each)),
        "the shortcut runs beside the stride-2 form into its own outputs only"
    );
    // Tile rows per register: `32 / w` on the narrow F(2x2, 3x3) images; F(4x4, 3x3) on 32 or
    // 16 columns, 2 or 4 (a band's 16 input rows are 4 tile rows, so only the last band's
    // last register may lack rows, which then lie outside the image); else 1.
    let stacked = F::stacked(w);
    // The images of each output, in order.
    let (max, sources): (bool, Vec<std::ops::Range<usize>>) = match outputs {
        Destination::Each | Destination::EachInto { .. } => {
            (false, (0..n).map(|i| i..i + 1).collect())
        }
        Destination::MaxOnto { .. } => {
            assert!(
                F::RUNNING_MAX && stacked == 1,
                "the running max is taken by the stride-1 forms at one tile row a register"
            );
            (true, std::iter::once(0..n).collect())
        }
    };
    use rayon::prelude::*;
    let zeros = vec![0.0f32; cout];
    let bands = h.div_ceil(BAND_ROWS);
    let plane = F::out_plane(h, w);
    let len = sources.len() * cout * plane;
    let into = match outputs {
        Destination::EachInto { dst, len: given } | Destination::MaxOnto { dst, len: given } => {
            assert_eq!(given, len, "the caller's outputs are not the outputs' size");
            Some(dst)
        }
        Destination::Each => None,
    };
    // The running max starts from zero (or from the caller's values); otherwise every
    // output is written once.
    let mut out: Vec<f32> = if into.is_some() {
        Vec::new()
    } else if max {
        vec![0.0; len]
    } else {
        Vec::with_capacity(len)
    };
    let mut job = Job {
        stacked,
        max,
        sources,
        x,
        packed,
        bias: bias.unwrap_or(&zeros),
        dst: super::SharedMut(into.unwrap_or(out.as_mut_ptr())),
        shortcut,
        blocks: channel_blocks(cout).collect(),
        vmap: F::VMAP,
        chunk: F::chunk(w),
        tile: F::TILE,
        plane,
        cin,
        cout,
        h,
        w,
        relu,
    };
    // Where a band is one register (small images), each task takes two images, so that the
    // multiply still runs on pairs of registers.
    if !max && job.registers_of(0).len() == 1 {
        job.sources = (0..n).step_by(2).map(|i| i..(i + 2).min(n)).collect();
    }
    (0..job.sources.len() * bands)
        .into_par_iter()
        .for_each(|t| {
            TRANSFORMED.with_borrow_mut(|buffers| {
                // SAFETY: as the caller promised, at the level the kernels run at (which the
                // CPU has: `isa::level` never exceeds it).
                unsafe {
                    #[cfg(target_arch = "x86_64")]
                    match level {
                        Isa::Avx512 => task_avx512::<F>(&job, t / bands, t % bands, buffers),
                        Isa::Avx2 => task_avx2::<F>(&job, t / bands, t % bands, buffers),
                        Isa::Portable => unreachable!("the Winograd forms run at AVX2 and above"),
                    }
                    // NEON is in aarch64's baseline: its one level, the portable one.
                    #[cfg(target_arch = "aarch64")]
                    match level {
                        Isa::Portable => task_neon::<F>(&job, t / bands, t % bands, buffers),
                        _ => unreachable!("aarch64 has the portable level only"),
                    }
                }
            })
        });
    if into.is_none() {
        // SAFETY: the tasks wrote every element of the `len` outputs (or `out` was zeroed).
        unsafe { out.set_len(len) };
    }
    out
}

/// `buffer` at least `len` long (zeros where it grows), never shorter than it was.
fn grow(buffer: &mut Vec<f32>, len: usize) {
    if buffer.len() < len {
        buffer.resize(len, 0.0);
    }
}

/// A task's scratch: `V` of one channel chunk, `M` of every channel block, the shortcut's
/// `M` (each for two registers).
type Buffers = (Vec<f32>, Vec<f32>, Vec<f32>);

/// What every task of one [`forward`] call shares.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
struct Job<'a> {
    /// Tile rows per register.
    stacked: usize,
    /// Eq. 16's running max onto the outputs.
    max: bool,
    /// The images of each output (or of each task, two by two), in order.
    sources: Vec<std::ops::Range<usize>>,
    x: &'a [f32],
    packed: &'a [f32],
    bias: &'a [f32],
    dst: super::SharedMut,
    shortcut: Option<Shortcut<'a>>,
    blocks: Vec<(usize, usize)>,
    vmap: &'static [usize],
    chunk: usize,
    tile: usize,
    plane: usize,
    cin: usize,
    cout: usize,
    h: usize,
    w: usize,
    relu: bool,
}

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
impl Job<'_> {
    /// Registers of 16 tiles of a band: along each tile row, or each over `stacked` tile rows
    /// from the first.
    fn registers_of(&self, band: usize) -> Vec<Register> {
        let (h, w) = (self.h, self.w);
        let tile_rows = band * BAND_ROWS / self.tile..((band + 1) * BAND_ROWS).min(h) / self.tile;
        if self.stacked > 1 {
            tile_rows
                .step_by(self.stacked)
                .map(|ty| Register {
                    h,
                    w,
                    ty,
                    tx0: 0,
                    tiles: 16,
                })
                .collect()
        } else {
            let tiles_w = w / self.tile;
            let along = |ty| {
                (0..tiles_w).step_by(16).map(move |tx0| Register {
                    h,
                    w,
                    ty,
                    tx0,
                    tiles: (tiles_w - tx0).min(16),
                })
            };
            tile_rows.flat_map(along).collect()
        }
    }
}

/// [`task`] at the AVX-512 level.
///
/// # Safety
/// As for [`task`]; the CPU must have AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn task_avx512<F: WinogradForm>(
    job: &Job,
    target: usize,
    band: usize,
    buffers: &mut Buffers,
) {
    task::<F, Avx512>(job, target, band, buffers)
}

/// [`task`] at the AVX2 level.
///
/// # Safety
/// As for [`task`]; the CPU must have AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn task_avx2<F: WinogradForm>(job: &Job, target: usize, band: usize, buffers: &mut Buffers) {
    task::<F, Avx2>(job, target, band, buffers)
}

/// [`task`] at aarch64's portable level, on NEON (in the target's baseline).
///
/// # Safety
/// As for [`task`].
#[cfg(target_arch = "aarch64")]
#[target_feature(enable = "neon")]
unsafe fn task_neon<F: WinogradForm>(job: &Job, target: usize, band: usize, buffers: &mut Buffers) {
    task::<F, Neon>(job, target, band, buffers)
}

/// One task of [`forward`]: band `band` of the images of `job.sources[target]`, image by
/// image (so a running max takes the images in order at every output), two registers at a
/// time (their `V` and `M` side by side, so that each weight loaded serves 32 tiles,
/// [`Lanes::accumulate`]); a last odd one alone.
///
/// # Safety
/// As for [`forward`], with `L`'s level available. Each task writes the output rows of its
/// own outputs (its images', or its group's) and band only, so the tasks together write all
/// the outputs (once each, or in turn for the images of a group, inside one task).
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
#[inline(always)]
unsafe fn task<F: WinogradForm, L: Lanes>(
    job: &Job,
    target: usize,
    band: usize,
    (v, m, m_sc): &mut Buffers,
) {
    use super::direct::dispatch_block;
    use s2::shortcut_output as shortcut_output_s2;
    use s2::SHORTCUT_VMAP;
    let Job {
        max,
        cin,
        cout,
        h,
        w,
        relu,
        plane,
        ..
    } = *job;
    let (vmap, chunk) = (job.vmap, job.chunk);
    let products = vmap.len();
    let image_len = cin * h * w;
    let registers = job.registers_of(band);
    let (v_len, m_len) = (F::INPUTS * chunk * 16, products * cout * 16);
    // The buffers only grow: the layers take turns on a thread, and shrinking them to each
    // task's size would zero the difference again at every regrowth (every value a task
    // reads it has written first).
    grow(v, 2 * v_len);
    grow(m, 2 * m_len);
    // The shortcut beside the form that computes it (none is given to another).
    let shortcut = if F::SHORTCUT { job.shortcut } else { None };
    let sc_products = SHORTCUT_VMAP.len();
    let sc_m_len = shortcut.map_or(0, |sc| sc_products * sc.cout * 16);
    grow(m_sc, 2 * sc_m_len);
    let items: Vec<(usize, Register)> = job.sources[target]
        .clone()
        .flat_map(|img| registers.iter().map(move |&r| (img, r)))
        .collect();
    for pair in items.chunks(2) {
        for ci0 in (0..cin).step_by(chunk) {
            let k = (cin - ci0).min(chunk);
            for (r, &(img, at)) in pair.iter().enumerate() {
                let xs = job.x.as_ptr().add(img * image_len);
                let vs = v.as_mut_ptr().add(r * v_len);
                F::input_transform::<L>(xs, at, ci0..ci0 + k, vs);
            }
            let (vp, regs) = (v.as_ptr(), pair.len());
            let chans = (cin, ci0, k);
            let (u, mp) = (job.packed.as_ptr(), m.as_mut_ptr());
            let blocks = job.blocks.iter().copied();
            accumulate_blocks::<L>(blocks, u, vmap, chans, vp, v_len, mp, m_len, regs);
            if let Some(sc) = shortcut {
                let (u, mp) = (sc.packed.as_ptr(), m_sc.as_mut_ptr());
                let blocks = channel_blocks(sc.cout);
                let vm = SHORTCUT_VMAP.as_slice();
                accumulate_blocks::<L>(blocks, u, vm, chans, vp, v_len, mp, sc_m_len, regs);
            }
        }
        for (r, &(img, at)) in pair.iter().enumerate() {
            if let Some(sc) = shortcut {
                for (start, cb) in channel_blocks(sc.cout) {
                    let mb = m_sc.as_ptr().add(r * sc_m_len + start * sc_products * 16);
                    let b = sc.bias.as_ptr().add(start);
                    let o = sc.dst.get().add((img * sc.cout + start) * plane);
                    dispatch_block!(cb, shortcut_output_s2::<_, L>(mb, b, o, at));
                }
            }
            // Output of image `img`: its own, or the group's running max.
            let output = if max { target } else { img };
            for &(start, cb) in &job.blocks {
                let mb = m.as_ptr().add(r * m_len + start * products * 16);
                let to = BlockOutputs {
                    bias: job.bias.as_ptr().add(start),
                    out: job.dst.get().add((output * cout + start) * plane),
                    relu,
                    max,
                };
                dispatch_block!(cb, output_transform::<_, F, L>(mb, to, at));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::direct::dispatch_block;

    fn values(seed: u32, len: usize) -> Vec<f32> {
        (0..len as u32)
            .map(|i| ((i.wrapping_mul(2_654_435_761) ^ seed) % 2001) as f32 / 1000.0 - 1.0)
            .collect()
    }

    /// ConvTranspose(4, 2, 1) of `n` images `[cin, h, w]` (weight `[cin, cout, 4, 4]`),
    /// summed in f64.
    fn conv_transpose_reference(
        x: &[f32],
        weight: &[f32],
        bias: &[f32],
        (n, cin, cout, h, w): (usize, usize, usize, usize, usize),
    ) -> Vec<f64> {
        let (ho, wo) = (2 * h, 2 * w);
        let mut out = vec![0.0f64; n * cout * ho * wo];
        for i in 0..n {
            for co in 0..cout {
                for oy in 0..ho {
                    for ox in 0..wo {
                        let mut acc = f64::from(bias[co]);
                        for ci in 0..cin {
                            for ky in 0..4 {
                                for kx in 0..4 {
                                    // oy = 2 iy - 1 + ky
                                    let (ny, nx) = (oy as isize + 1 - ky, ox as isize + 1 - kx);
                                    if ny % 2 != 0 || nx % 2 != 0 {
                                        continue;
                                    }
                                    let (iy, ix) = (ny / 2, nx / 2);
                                    if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize {
                                        continue;
                                    }
                                    let xv =
                                        x[((i * cin + ci) * h + iy as usize) * w + ix as usize];
                                    let wv = weight
                                        [((ci * cout + co) * 4 + ky as usize) * 4 + kx as usize];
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

    /// Every form, on every layout of the 16 tiles it has (a tile row a register with a
    /// partial last register, the narrow and the stacked rows), two images (one task each,
    /// or two a task), with and without ReLU, and Eq. 16's running max onto the caller's
    /// map: at AVX2 (on aarch64, at NEON, the portable level), the sums written out in f64
    /// within rounding; at AVX-512, where the CPU has it, the same bits as at AVX2.
    #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
    #[test]
    fn every_form_computes_its_layer_and_the_levels_agree_bit_for_bit() {
        // The level checked against the sums: AVX2 on x86-64, NEON on aarch64.
        #[cfg(target_arch = "x86_64")]
        let (base, avx512) = {
            if !lanes::Avx2::available() {
                eprintln!("skipped: no AVX2 and FMA on this CPU");
                return;
            }
            (Isa::Avx2, lanes::Avx512::available())
        };
        #[cfg(target_arch = "aarch64")]
        let (base, avx512) = (Isa::Portable, false);
        // (form, cin, cout, h, w, relu, running max)
        let cases = [
            (Form::Conv3x3, 16, 8, 6, 34, true, false),
            (Form::Conv3x3, 16, 12, 16, 16, false, false),
            (Form::Conv3x3, 8, 5, 8, 8, true, false),
            (Form::Conv3x3, 8, 13, 4, 32, true, true),
            (Form::Conv3x3F4, 16, 7, 8, 68, false, false),
            (Form::Conv3x3F4, 16, 4, 8, 32, true, false),
            (Form::Conv3x3F4, 64, 3, 16, 16, false, false),
            (Form::Conv3x3F4, 8, 9, 4, 64, true, true),
            (Form::Conv3x3S2, 16, 6, 8, 64, true, false),
            (Form::Conv3x3S2, 64, 5, 8, 32, false, false),
            (Form::Conv3x3S2, 12, 16, 8, 64, true, false),
            (Form::Conv3x3S2, 16, 32, 8, 32, true, false),
            (Form::Conv3x3S2, 32, 9, 16, 16, false, false),
            (Form::Subpixel, 16, 16, 8, 8, true, false),
            (Form::Subpixel, 16, 20, 4, 16, false, false),
            (Form::Subpixel, 16, 17, 6, 34, true, false),
        ];
        let n = 2;
        for (case, &(form, cin, cout, h, w, relu, max)) in cases.iter().enumerate() {
            let seed = case as u32 * 8;
            let x = values(seed + 1, n * cin * h * w);
            let bias = values(seed + 3, cout);
            let dims = (n, cin, cout, h, w);
            let (packed, reference) = match form {
                Form::Subpixel => {
                    let weight = values(seed + 2, cin * cout * 16);
                    let at = |ci, co, ky, kx| weight[((ci * cout + co) * 4 + ky) * 4 + kx];
                    let taps = [[(-1, 3), (0, 1)], [(0, 2), (1, 0)]];
                    let packed = subpixel::pack_subpixel_winograd(at, cin, cout, &taps);
                    (packed, conv_transpose_reference(&x, &weight, &bias, dims))
                }
                _ => {
                    let weight = values(seed + 2, cout * cin * 9);
                    let packed = match form {
                        Form::Conv3x3 => f2::pack_winograd(&weight, cout, cin),
                        Form::Conv3x3F4 => f4::pack(&weight, cout, cin),
                        _ => s2::pack(&weight, cout, cin),
                    };
                    let stride = if form == Form::Conv3x3S2 { 2 } else { 1 };
                    (
                        packed,
                        crate::kernels::reference::conv3x3(&x, &weight, &bias, dims, stride),
                    )
                }
            };
            let relu_of = |v: f64| if relu { v.max(0.0) } else { v };
            // The caller's map for the running max: one output's values.
            let start = values(seed + 4, reference.len() / n);
            let want: Vec<f64> = if max {
                // The running max from the caller's values, over the images' ReLU'd maps.
                let plane = start.len();
                (0..plane)
                    .map(|o| {
                        (0..n).fold(f64::from(start[o]), |m, i| {
                            m.max(reference[i * plane + o].max(0.0))
                        })
                    })
                    .collect()
            } else {
                reference.iter().map(|&v| relu_of(v)).collect()
            };
            let run = |level: Isa| -> Vec<f32> {
                let mut dst = start.clone();
                let outputs = if max {
                    Destination::MaxOnto {
                        dst: dst.as_mut_ptr(),
                        len: dst.len(),
                    }
                } else {
                    Destination::Each
                };
                let relu = relu || max;
                // SAFETY: the CPU has `level` (checked above); the buffers have the sizes
                // `forward` needs, the packing is `form`'s, and each case is a size its form
                // takes.
                let out = unsafe {
                    forward(
                        level,
                        form,
                        &packed,
                        Some(&bias),
                        &x,
                        n,
                        cin,
                        cout,
                        h,
                        w,
                        relu,
                        outputs,
                        None,
                    )
                };
                if max {
                    dst
                } else {
                    out
                }
            };
            let got = run(base);
            assert_eq!(got.len(), want.len(), "case {case} ({form:?})");
            for (o, (&g, &r)) in got.iter().zip(&want).enumerate() {
                let tol = 2e-5 * (cin as f64 * 9.0).sqrt() * r.abs().max(1.0);
                assert!(
                    (f64::from(g) - r).abs() <= tol,
                    "case {case} ({form:?}), output {o}: {g} against {r}"
                );
            }
            if avx512 {
                let wide = run(Isa::Avx512);
                let same = wide
                    .iter()
                    .zip(&got)
                    .all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "case {case} ({form:?}): AVX-512 and AVX2 differ");
            }
        }
    }

    /// [`accumulate`] on two registers and three blocks at once gives each register and block
    /// the bits it gets alone (one register, one block): overwriting (`first`) and adding
    /// onto earlier sums, a channel range starting inside `Cin`, every block width, and a
    /// component map that reuses components.
    #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
    #[test]
    fn accumulate_on_two_registers_equals_each_alone() {
        fn check<L: Lanes>() {
            let (cin, ci0, k, blocks) = (21usize, 5usize, 13usize, 3usize);
            let vmap = subpixel::SUBPIXEL_VMAP;
            for cb in 1..=12 {
                let (u_block, m_block) = (vmap.len() * cin * cb, vmap.len() * cb * 16);
                let u = values(1, blocks * u_block);
                let v: Vec<Vec<f32>> = (0..2)
                    .map(|r| values(2 + r, subpixel::SUBPIXEL_INPUTS * k * 16))
                    .collect();
                let start: Vec<Vec<f32>> =
                    (0..2).map(|r| values(4 + r, blocks * m_block)).collect();
                for first in [true, false] {
                    let mut alone = start.clone();
                    let mut pair = start.clone();
                    // SAFETY: the CPU has `L`'s level (checked by the caller); the buffers have the sizes
                    // `accumulate` needs for `blocks` blocks of `cb`, `cin`, `k` and `vmap`.
                    unsafe {
                        for (r, m) in alone.iter_mut().enumerate() {
                            for b in 0..blocks {
                                dispatch_block!(
                                    cb,
                                    accumulate::<_, 1, L>(
                                        1,
                                        [v[r].as_ptr()],
                                        u.as_ptr().add(b * u_block),
                                        cin,
                                        ci0,
                                        k,
                                        [m.as_mut_ptr().add(b * m_block)],
                                        first,
                                        &vmap
                                    )
                                );
                            }
                        }
                        let (m0, m1) = pair.split_at_mut(1);
                        dispatch_block!(
                            cb,
                            accumulate::<_, 2, L>(
                                blocks,
                                [v[0].as_ptr(), v[1].as_ptr()],
                                u.as_ptr(),
                                cin,
                                ci0,
                                k,
                                [m0[0].as_mut_ptr(), m1[0].as_mut_ptr()],
                                first,
                                &vmap
                            )
                        );
                    }
                    for r in 0..2 {
                        let same = alone[r]
                            .iter()
                            .zip(&pair[r])
                            .all(|(a, b)| a.to_bits() == b.to_bits());
                        assert!(same, "block {cb}, first {first}, register {r}");
                    }
                }
            }
        }
        lanes::at_every_level!(check);
    }
}
