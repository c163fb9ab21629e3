//! Compute kernels for lieposenet on raw `f32` slices: GEMM, convolution, pooling.
//!
//! This crate knows nothing of tensors or tapes. Every buffer is a plain slice in NCHW
//! layout (contiguous), and every fast kernel has an obviously-correct twin in [`naive`]
//! with the same signature, which the tests use as the oracle.
//!
//! Structure, so that later per-ISA work has a clear home:
//! - [`micro`] holds the per-ISA register-blocked microkernels (AVX-512F, AVX2 + FMA, NEON,
//!   portable), picked once at run time, and the packed-panel layout they read.
//! - [`gemm`] is the strided sgemm: our own BLIS-style blocked driver over the active
//!   microkernel (single-threaded inside; parallelism is ours, through rayon, everywhere).
//! - [`conv`] is a generic blocked driver: a tiling plan, packing (im2col / col2im) and
//!   GEMM calls. Packing routines live in `conv::im2col` and are the place for SIMD later.
//! - [`bf16`] is bf16 arithmetic with f32 accumulation (`vdpbf16ps` and a portable emulation
//!   of it, bit-identical): a GEMM, and pair microkernels that the [`conv`] driver runs when
//!   [`precision`] is [`Precision::Bf16`].
//! - [`pool`] holds max pooling and global average pooling.
//! - [`memory`] sets glibc's allocator up for large buffers freed and taken again each step.
//!
//! Shape errors are programmer errors here and panic with a message; user-data validation
//! happens in the layers above.

pub mod bf16;
pub mod conv;
pub mod gemm;
mod geom;
pub mod memory;
pub mod micro;
pub mod naive;
mod par;
pub mod pool;
#[doc(hidden)]
pub mod testdata;
pub mod winograd;

pub use pool::{
    global_avgpool_backward, global_avgpool_forward, maxpool2d_backward, maxpool2d_forward,
    maxpool2d_forward_values,
};

pub use geom::{Conv2dGeom, Pool2dGeom, NO_ARGMAX};
pub use par::{refill_zeros_par, zeroed_par};

/// How the public convolution entry points pick between Winograd and the direct driver.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WinogradPolicy {
    /// [`winograd::choose`]'s per-layer cost model (the default).
    Auto,
    /// Always the direct driver.
    Off,
    /// That tile wherever Winograd applies.
    F2,
    F4,
}

impl WinogradPolicy {
    pub fn parse(s: &str) -> Option<WinogradPolicy> {
        match s.trim().to_ascii_lowercase().as_str() {
            "" | "auto" => Some(WinogradPolicy::Auto),
            "off" | "direct" | "none" => Some(WinogradPolicy::Off),
            "f2" => Some(WinogradPolicy::F2),
            "f4" => Some(WinogradPolicy::F4),
            _ => None,
        }
    }
}

static POLICY: std::sync::atomic::AtomicU8 = std::sync::atomic::AtomicU8::new(u8::MAX);

/// The policy in use: set by [`set_winograd_policy`], else `LIEPOSENET_WINOGRAD`
/// (`auto`, `off`, `f2`, `f4`; read once), else `Auto`.
pub fn winograd_policy() -> WinogradPolicy {
    use std::sync::atomic::Ordering;
    const ALL: [WinogradPolicy; 4] = [
        WinogradPolicy::Auto,
        WinogradPolicy::Off,
        WinogradPolicy::F2,
        WinogradPolicy::F4,
    ];
    let v = POLICY.load(Ordering::Relaxed);
    if let Some(&p) = ALL.get(v as usize) {
        return p;
    }
    let s = std::env::var("LIEPOSENET_WINOGRAD").unwrap_or_default();
    let p = WinogradPolicy::parse(&s)
        .unwrap_or_else(|| panic!("LIEPOSENET_WINOGRAD={s:?}: expected auto, off, f2 or f4"));
    let _ = POLICY.compare_exchange(u8::MAX, p as u8, Ordering::Relaxed, Ordering::Relaxed);
    ALL[POLICY.load(Ordering::Relaxed) as usize]
}

/// Overrides the policy for the rest of the process (benches and tests that compare paths).
pub fn set_winograd_policy(p: WinogradPolicy) {
    POLICY.store(p as u8, std::sync::atomic::Ordering::Relaxed);
}

/// The arithmetic of the convolutions (see [`set_precision`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Precision {
    /// f32 everywhere (the default).
    Fp32,
    /// Direct convolutions take bf16 inputs and weights (rounded to nearest even) and sum in
    /// f32, as PyTorch's CPU autocast does; the 3×3 stride-1 layers keep f32 Winograd where
    /// [`bf16_keeps_winograd`] says so.
    Bf16,
}

static PRECISION: std::sync::atomic::AtomicU8 = std::sync::atomic::AtomicU8::new(0);

/// The precision in use (f32 unless [`set_precision`] said otherwise).
pub fn precision() -> Precision {
    match PRECISION.load(std::sync::atomic::Ordering::Relaxed) {
        1 => Precision::Bf16,
        _ => Precision::Fp32,
    }
}

/// Sets the precision for the rest of the process. bf16 needs [`bf16::available`].
pub fn set_precision(p: Precision) {
    PRECISION.store(p as u8, std::sync::atomic::Ordering::Relaxed);
}

/// Whether, in bf16, the layers the cost model gives to Winograd keep f32 Winograd: yes
/// unless `LIEPOSENET_BF16_WINOGRAD=off` (read once), which runs bf16 direct convolution on
/// every layer. F4 does a quarter of a direct 3×3's
/// multiplies, which outruns the bf16 kernel's gain, and its error stays f32's, where bf16
/// Winograd would amplify bf16's rounding by its transforms: F2 to 1.9× and F4 to 12×
/// bf16 direct's error (`benches/bf16_choice.rs`, docs/benchmarks.md).
pub fn bf16_keeps_winograd() -> bool {
    static KEEP: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *KEEP.get_or_init(|| {
        let s = std::env::var("LIEPOSENET_BF16_WINOGRAD").unwrap_or_default();
        !matches!(s.trim().to_ascii_lowercase().as_str(), "off" | "0" | "no")
    })
}

static BF16_MIN_COLUMNS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(512);

/// Sets the fewest GEMM columns (output pixels of the batch) at which, in bf16, a direct
/// layer runs the bf16 kernel (default 512; 0: every direct layer), for tests and benches.
pub fn set_bf16_min_columns(n: usize) {
    BF16_MIN_COLUMNS.store(n, std::sync::atomic::Ordering::Relaxed);
}

/// Whether a layer that runs direct runs the bf16 kernel in this pass (every layer with
/// `LIEPOSENET_BF16_WINOGRAD=off`). A stride-1 forward (and inference) runs as an implicit
/// GEMM on the input's pair planes (by columns on planes of 8×11 and up, by pixels on smaller
/// ones), and a stride-1 backward-data as such a forward
/// ([`conv::backward_data_as_forward`]); both run bf16 where
/// [`bf16_forward_ns`] is below the f32 direct kernel's modelled cost. A strided 3×3 or 7×7
/// forward runs bf16 (as an implicit GEMM on the input's phases, except the 7×7 stem, whose 3
/// channels take B panels packed straight as bf16 pairs from one rounded copy of the input), which
/// beat the f32 kernel on every such layer of ResNet34 down to 88 columns (layer 4 at batch
/// 1, 256×341: 0.76 ms against 1.39 in inference). Elsewhere (1×1 layers, whose f32 packing is
/// one copy per pixel, and the other backward passes, which pack in f32 and round the
/// panels) the bf16 kernel runs from [`set_bf16_min_columns`]'s 512 columns: below that
/// (layer 4 at 64×85: 192) rounding the packed weights on every call cost more than the bf16
/// kernel saved, measured 1.79 ms f32 against 2.80 ms bf16 there, where 768 columns already
/// gave 1.43 against 1.03.
fn bf16_direct(g: &Conv2dGeom, pass: winograd::Pass) -> bool {
    if precision() != Precision::Bf16 {
        return false;
    }
    if !bf16_keeps_winograd() {
        return true;
    }
    let min = BF16_MIN_COLUMNS.load(std::sync::atomic::Ordering::Relaxed);
    let cols = g.n * g.out_h() * g.out_w();
    let cheaper =
        || bf16_forward_ns(g, pass).is_some_and(|b| b < winograd::modelled_ns(g, pass, None));
    match pass {
        winograd::Pass::Forward | winograd::Pass::Inference
            if g.sh == 1 && g.sw == 1 && conv::runs_implicit(g) =>
        {
            cheaper()
        }
        winograd::Pass::Forward | winograd::Pass::Inference => g.kh * g.kw > 1 || cols >= min,
        winograd::Pass::BackwardData => match conv::backward_data_as_forward(g) {
            Some(gt) if conv::runs_implicit(&gt) => cheaper(),
            Some(gt) => gt.kh * gt.kw > 1 || gt.n * gt.out_h() * gt.out_w() >= min,
            None => cols >= min,
        },
        winograd::Pass::BackwardWeight => cols >= min,
    }
}

/// Whether a bf16 backward-weight of `g` runs as the implicit GEMM over pixel pairs: a
/// stride-1 layer with a kernel larger than 1×1 on planes of 1,024 pixels and more (layer 1
/// from 128×171 input). There it took 0.55–0.81× f32 Winograd F4's time on one thread; on
/// 16×22 planes (layer 2 at 128×171) 1.1–1.3×.
fn bf16_implicit_backward_weight(g: &Conv2dGeom) -> bool {
    precision() == Precision::Bf16
        && g.kh * g.kw > 1
        && g.out_h() * g.out_w() >= 1024
        && conv::backward_weight_implicit_applies(g, bf16::micro())
}

/// In bf16, the modelled time of the bf16 direct kernel for `pass` of `g` where it runs as a
/// forward (forward, inference, stride-1 backward-data), in the Winograd model's units.
fn bf16_forward_ns(g: &Conv2dGeom, pass: winograd::Pass) -> Option<f64> {
    use winograd::Pass;
    match pass {
        Pass::Forward | Pass::Inference => Some(winograd::bf16_direct_ns(g, pass)),
        Pass::BackwardData => {
            conv::backward_data_as_forward(g).map(|gt| winograd::bf16_direct_ns(&gt, Pass::Forward))
        }
        Pass::BackwardWeight => None,
    }
}

fn winograd_tile(g: &Conv2dGeom, pass: winograd::Pass) -> Option<winograd::Tile> {
    if precision() == Precision::Bf16 && !bf16_keeps_winograd() {
        return None;
    }
    let tile = match winograd_policy() {
        WinogradPolicy::Auto => winograd::choose(g, pass),
        WinogradPolicy::Off => None,
        WinogradPolicy::F2 => winograd::supports(g).then_some(winograd::Tile::F2),
        WinogradPolicy::F4 => winograd::supports(g).then_some(winograd::Tile::F4),
    };
    // In bf16 the forward and backward-data of a 3×3 stride-1 layer run bf16 direct where
    // that is modelled faster than its f32 tile (small planes and layer 1: see
    // `winograd::bf16_direct_ns`); backward-weight keeps f32 Winograd.
    match tile {
        Some(t)
            if precision() == Precision::Bf16
                && winograd_policy() == WinogradPolicy::Auto
                && bf16_forward_ns(g, pass)
                    .is_some_and(|b| b < winograd::modelled_ns(g, pass, Some(t))) =>
        {
            None
        }
        t => t,
    }
}

/// `y = conv(x, w)`, overwritten: Winograd for the 3×3 stride-1 layers where it pays
/// ([`winograd::choose`]), the direct implicit-GEMM driver ([`conv`]) for everything else.
pub fn conv2d_forward(g: &Conv2dGeom, x: &[f32], w: &[f32], y: &mut [f32]) {
    match winograd_tile(g, winograd::Pass::Forward) {
        Some(t) => winograd::forward(g, t, x, w, y),
        None if bf16_direct(g, winograd::Pass::Forward) => {
            conv::conv2d_forward_on(bf16::micro(), g, &conv::Tuning::default(), x, w, None, y)
        }
        None => conv::conv2d_forward(g, x, w, y),
    }
}

/// Inference's forward with output channel `co`'s kernel scaled by `scale[co]` (the folded
/// batch-norm), without writing a scaled copy of the weights: the algorithm chosen for weights
/// prepared once ([`winograd::Pass::Inference`], which may differ from [`conv2d_forward`]'s
/// where the weight transform is what made a tile lose), and the same bits as that
/// algorithm on the weights `w[co, ..] * scale[co]` and as [`conv2d_forward_prepared`].
pub fn conv2d_forward_scaled(g: &Conv2dGeom, x: &[f32], w: &[f32], scale: &[f32], y: &mut [f32]) {
    match winograd_tile(g, winograd::Pass::Inference) {
        Some(t) => winograd::Plan::new(micro::Micro::active(), g, t).forward_scaled(x, w, scale, y),
        None if bf16_direct(g, winograd::Pass::Inference) => {
            let t = conv::Tuning::default();
            conv::conv2d_forward_on(bf16::micro(), g, &t, x, w, Some(scale), y)
        }
        None => conv::conv2d_forward_scaled(g, x, w, scale, y),
    }
}

/// How a forward runs a geometry.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum FwdAlgo {
    Winograd(winograd::Tile),
    Taps,
    Im2col,
    /// im2col on the bf16 pair kernel.
    Bf16,
}

/// How inference ([`PreparedConv`], [`conv2d_forward_scaled`]) runs a geometry.
fn fwd_algo(g: &Conv2dGeom) -> FwdAlgo {
    match winograd_tile(g, winograd::Pass::Inference) {
        Some(t) => FwdAlgo::Winograd(t),
        None if bf16_direct(g, winograd::Pass::Inference) => FwdAlgo::Bf16,
        None if conv::forward_by_taps(g) => FwdAlgo::Taps,
        None => FwdAlgo::Im2col,
    }
}

/// A convolution's weights (with inference's folded batch-norm scale) packed or transformed
/// once for the algorithm [`conv2d_forward_scaled`] picks, so repeated inference calls skip
/// that work: [`conv2d_forward_prepared`] gives the same bits. Valid for the geometries
/// [`PreparedConv::fits`] accepts (same weight shape, algorithm and microkernel).
#[derive(Debug)]
pub struct PreparedConv {
    algo: FwdAlgo,
    isa: micro::Isa,
    dims: [usize; 4],
    data: Vec<f32>,
}

impl PreparedConv {
    /// Prepares `w` (c_out × c_in × kh × kw) scaled per output channel by `scale` for `g`.
    pub fn new(g: &Conv2dGeom, w: &[f32], scale: &[f32]) -> PreparedConv {
        // Inference from here on: the training transforms' cached buffer (up to one layer's
        // U or dU, 21 MB at layer 4) would only add to its memory.
        winograd::release_scratch();
        let algo = fwd_algo(g);
        let data = match algo {
            FwdAlgo::Winograd(t) => {
                winograd::Plan::new(micro::Micro::active(), g, t).prepare_forward_scaled(w, scale)
            }
            FwdAlgo::Taps | FwdAlgo::Im2col => conv::prepare_forward_scaled(g, w, scale),
            FwdAlgo::Bf16 => conv::prepare_forward_scaled_on(bf16::micro(), g, w, scale),
        };
        PreparedConv {
            algo,
            isa: micro::active(),
            dims: [g.c_out, g.c_in, g.kh, g.kw],
            data,
        }
    }

    /// Whether these prepared weights serve `g`'s forward.
    pub fn fits(&self, g: &Conv2dGeom) -> bool {
        self.dims == [g.c_out, g.c_in, g.kh, g.kw]
            && self.algo == fwd_algo(g)
            && self.isa == micro::active()
    }

    /// Bytes held.
    pub fn bytes(&self) -> usize {
        self.data.len() * std::mem::size_of::<f32>()
    }
}

/// [`conv2d_forward_scaled`] on weights prepared by [`PreparedConv::new`]: the same bits.
/// Panics unless `p.fits(g)`.
pub fn conv2d_forward_prepared(g: &Conv2dGeom, p: &PreparedConv, x: &[f32], y: &mut [f32]) {
    assert!(
        p.fits(g),
        "conv2d_forward_prepared: weights prepared for another geometry"
    );
    match p.algo {
        FwdAlgo::Winograd(t) => {
            winograd::Plan::new(micro::Micro::active(), g, t).forward_prepared(&p.data, x, y)
        }
        FwdAlgo::Taps | FwdAlgo::Im2col => conv::forward_prepared(g, &p.data, x, y),
        FwdAlgo::Bf16 => conv::forward_prepared_on(bf16::micro(), g, &p.data, x, y),
    }
}

/// `dx` = the adjoint of [`conv2d_forward`] in `x` applied to `dy`, overwritten.
pub fn conv2d_backward_data(g: &Conv2dGeom, dy: &[f32], w: &[f32], dx: &mut [f32]) {
    match winograd_tile(g, winograd::Pass::BackwardData) {
        Some(t) => winograd::backward_data(g, t, dy, w, dx),
        None if bf16_direct(g, winograd::Pass::BackwardData) => {
            let t = conv::Tuning::default();
            conv::conv2d_backward_data_on(bf16::micro(), g, &t, dy, w, dx)
        }
        None => conv::conv2d_backward_data(g, dy, w, dx),
    }
}

/// `dw` = the gradient of `Σ dy·conv(x, w)` in `w`, overwritten.
pub fn conv2d_backward_weight(g: &Conv2dGeom, x: &[f32], dy: &[f32], dw: &mut [f32]) {
    if bf16_implicit_backward_weight(g) {
        return conv::conv2d_backward_weight_implicit(bf16::micro(), g, x, dy, dw);
    }
    match winograd_tile(g, winograd::Pass::BackwardWeight) {
        Some(t) => winograd::backward_weight(g, t, x, dy, dw),
        None if bf16_direct(g, winograd::Pass::BackwardWeight) => {
            let t = conv::Tuning::default();
            conv::conv2d_backward_weight_on(bf16::micro(), g, &t, x, dy, dw)
        }
        None => conv::conv2d_backward_weight(g, x, dy, dw),
    }
}

/// The algorithm [`conv2d_forward`], [`conv2d_backward_data`] and [`conv2d_backward_weight`]
/// use for a geometry, as `"fwd / bwd-data / bwd-weight"` (for benches and breakdowns).
pub fn conv_algorithm(g: &Conv2dGeom) -> String {
    use winograd::Pass;
    let name = |p: Pass| match winograd_tile(g, p) {
        _ if p == Pass::BackwardWeight && bf16_implicit_backward_weight(g) => "bf16 implicit",
        Some(winograd::Tile::F2) => "wino F2",
        Some(winograd::Tile::F4) => "wino F4",
        Some(winograd::Tile::F2x3) => "wino F2x3",
        Some(winograd::Tile::F4x3) => "wino F4x3",
        None if bf16_direct(g, p) => "bf16 direct",
        None => "direct",
    };
    format!(
        "{} / {} / {}",
        name(Pass::Forward),
        name(Pass::BackwardData),
        name(Pass::BackwardWeight)
    )
}
