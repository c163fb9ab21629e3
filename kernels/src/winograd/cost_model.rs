//! The cost model that picks a tile, or the direct kernel, per pass and geometry.

use super::forward::FwdPlan;
use super::plan::supports;
use super::tiles::Tile;
use super::wide::wide_input;
use crate::geom::Conv2dGeom;
use crate::micro::Micro;

/// Which of the three convolution kernels a choice is for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Pass {
    Forward,
    BackwardData,
    BackwardWeight,
    /// The forward from weights transformed once and reused (`prepare_forward_scaled`,
    /// inference): modelled without the weight transform.
    Inference,
}

/// Cost-model constants in nanoseconds: least-squares fits (relative error weighting) to the
/// medians of `benches/winograd.rs` (`LIEPOSENET_WINOGRAD=off`, so its "direct" column is the
/// direct kernel) at 2 threads, batch 32, both inputs, two runs: 192 Winograd timings (4 tiles)
/// and 48 direct ones, on the 2-core Xeon with AVX-512 of 2026-12-17 (lscpu family 6 model
/// 167). With them [`choose`] picked the fastest measured method in 48 of 48 cases at 2 threads
/// and in 22 of 24 at 1 thread (the other two within 1.11× of the fastest). A per-image weight
/// term for the direct kernel (an earlier fit's) came out negative here and was dropped.
mod model {
    /// Winograd's ξ-wise GEMMs, per FLOP issued (tiles and channels padded to the tile shape).
    pub const WINO_NS_PER_FLOP: f64 = 0.00451;
    /// Data transforms (input, output or their adjoints), per transformed value.
    pub const NS_PER_TRANSFORMED: f64 = 0.420;
    /// Weight transform (or its adjoint), per transformed value.
    pub const NS_PER_WEIGHT_VALUE: f64 = 0.524;
    /// Direct forward / backward-data (implicit-GEMM), per FLOP.
    pub const DIRECT_NS_PER_FLOP: f64 = 0.00525;
    /// Direct backward-weight, per FLOP.
    pub const DIRECT_BW_NS_PER_FLOP: f64 = 0.00533;
    /// The forward and backward-data transforms' cost on 16 tiles at once against 8 (`wide`),
    /// fitted with the other constants held (and the machine's speed against them, 0.91) to
    /// 240 timings of every tile on ResNet34's 3×3 stride-1 layers at 64×85, 128×171 (batch
    /// 32) and 256×341 (batch 16), four passes, 2 threads, the allocator tuned as the trainer
    /// runs it, on an AMD EPYC (lscpu family 26 model 2, AVX-512):
    /// `kernels/benches/winograd_fit.rs`, `benches/winograd_fit.py`. The Winograd timings'
    /// median relative error fell from 0.18 to 0.12 with it. Other runs fitted 0.51 and 0.78;
    /// every one of the three picks the same tiles on those layers.
    pub const WIDE_TRANSFORM_FACTOR: f64 = 0.67;
}

/// Modelled time (ns) of one pass by Winograd with `tile` on `micro`.
fn cost(g: &Conv2dGeom, pass: Pass, tile: Tile, micro: &Micro) -> f64 {
    let [gemm, data, weights] = terms(g, pass, tile, micro.mr, micro.nr);
    let f = match wide(pass, micro) {
        true => model::WIDE_TRANSFORM_FACTOR,
        false => 1.0,
    };
    gemm + data * f + weights
}

/// Whether `pass` runs its data transforms on 16 tiles at once on `micro` (forward,
/// backward-data and inference on the AVX-512 path; backward-weight's keep 8 channels).
fn wide(pass: Pass, micro: &Micro) -> bool {
    pass != Pass::BackwardWeight && wide_input(micro.isa)
}

/// The model's three terms (ns) of one pass by Winograd with `tile`: the GEMMs, the data
/// transforms (as the 8-tile build runs them) and the weight transform.
fn terms(g: &Conv2dGeom, pass: Pass, tile: Tile, mr: usize, nr: usize) -> [f64; 3] {
    let t = tile.points() as f64;
    // Backward-data is the forward conv from c_out to c_in producing the h × w plane.
    let (ci, co, oh, ow) = match pass {
        Pass::BackwardData => (g.c_out, g.c_in, g.h, g.w),
        _ => (g.c_in, g.c_out, g.out_h(), g.out_w()),
    };
    let tiles = g.n * tile.count(oh, ow);
    let up = |v: usize, q: usize| v.div_ceil(q) as f64 * q as f64;
    let gemm = match pass {
        // M = c_out (padded to mr), N = tiles (padded to nr), K = c_in.
        Pass::Forward | Pass::BackwardData | Pass::Inference => {
            2.0 * t * up(co, mr) * ci as f64 * up(tiles, nr)
        }
        // M = c_out, N = c_in (padded to nr), K = tiles.
        Pass::BackwardWeight => 2.0 * t * up(co, mr) * up(ci, nr) * tiles as f64,
    };
    // The forward's input transform runs once per c_out block.
    let ncob = match pass {
        Pass::Forward | Pass::BackwardData | Pass::Inference => {
            FwdPlan::new_mn(mr, nr, t as usize, tiles.max(1), ci, co).ncob
        }
        Pass::BackwardWeight => 1,
    };
    let data = t * tiles as f64 * (ci * ncob + co) as f64;
    let weights = match pass {
        Pass::Inference => 0.0,
        _ => t * (ci * co) as f64,
    };
    [
        gemm * model::WINO_NS_PER_FLOP,
        data * model::NS_PER_TRANSFORMED,
        weights * model::NS_PER_WEIGHT_VALUE,
    ]
}

/// [`modelled_ns`]'s three terms (ns) for `tile` on the active kernel, with the data
/// transforms' term as the 8-tile build runs them, and whether the 16-tile build runs them
/// (where [`modelled_ns`] scales that term): what `benches/winograd_fit.py` fits the factor to.
pub fn modelled_terms(g: &Conv2dGeom, pass: Pass, tile: Tile) -> ([f64; 3], bool) {
    let micro = pass_micro(g, pass, Some(tile));
    (terms(g, pass, tile, micro.mr, micro.nr), wide(pass, micro))
}

/// The model's time (ns) for one pass of `g` by Winograd with `tile` on the active kernel,
/// or by the f32 direct kernel (`None`): what [`choose`] compares (for the bf16 choice and
/// benches).
pub fn modelled_ns(g: &Conv2dGeom, pass: Pass, tile: Option<Tile>) -> f64 {
    match tile {
        Some(t) => cost(g, pass, t, pass_micro(g, pass, tile)),
        None => direct_cost(g, pass),
    }
}

/// The kernel each pass runs a tile on: backward-weight's columns are c_in, inference's
/// (`conv_core_u`) the tiles; `for_columns` picks the kernel that suits them.
fn pass_micro(g: &Conv2dGeom, pass: Pass, tile: Option<Tile>) -> &'static Micro {
    match pass {
        Pass::BackwardWeight => Micro::active().for_columns(g.c_in),
        Pass::Inference => {
            let t = tile.map_or(0, |t| t.count(g.out_h(), g.out_w()));
            Micro::active().for_columns(g.n * t)
        }
        _ => Micro::active(),
    }
}

/// bf16 direct convolution's forward (`pass` Forward, weights packed per call) or inference
/// (weights packed once) in the model's units, also for a stride-1 backward-data run as the
/// forward of its flipped kernel (`conv::backward_data_as_forward`); where a stride-1 layer runs
/// as an implicit GEMM its multiplies include the dropped padding columns,
/// and by pixels count only the kernel rows its tiles run (`conv::implicit_overhead`). A
/// least-squares fit (relative error weighting, each layer weighted by how many times ResNet34
/// runs it) to 46 timings of the 3×3 stride-1 layers of ResNet34 (forward, inference and
/// backward-data at 64×85 and 128×171 batch 32, 256×341 batch 16 and 1; 2 threads,
/// `vdpbf16ps`, the allocator tuned as the trainer runs it) on an AMD EPYC (lscpu family 26
/// model 2), the fastest of 3 runs each, divided by the median ratio of that machine's
/// Winograd timings to [`modelled_ns`] (0.974, with the 16-tile transforms' factor;
/// backward-data's alone 0.97× the forward's, so one set serves both): `kernels/benches/bf16_fit.rs` and `benches/bf16_fit.py`. Per FLOP, per weight
/// packed, per input value rounded.
pub fn bf16_direct_ns(g: &Conv2dGeom, pass: Pass) -> f64 {
    const NS_PER_FLOP: f64 = 0.001632;
    const NS_PER_WEIGHT: f64 = 0.972;
    const NS_PER_INPUT: f64 = 0.877;
    let weights = match pass {
        Pass::Inference => 0.0,
        _ => (g.c_out * g.c_in * g.kh * g.kw) as f64,
    };
    g.flops() * crate::conv::implicit_overhead(g) * NS_PER_FLOP
        + weights * NS_PER_WEIGHT
        + (g.n * g.c_in * g.h * g.w) as f64 * NS_PER_INPUT
}

/// Modelled time (ns) of the direct kernel.
fn direct_cost(g: &Conv2dGeom, pass: Pass) -> f64 {
    match pass {
        Pass::Forward | Pass::BackwardData | Pass::Inference => {
            g.flops() * model::DIRECT_NS_PER_FLOP
        }
        Pass::BackwardWeight => g.flops() * model::DIRECT_BW_NS_PER_FLOP,
    }
}

/// The tile for one pass of `g`, or `None` where the direct kernel is modelled cheaper (or
/// Winograd does not apply). The model (`model`) counts the ξ-wise GEMM FLOPs including the
/// padding of edge tiles past the plane and of channels and tiles to the microkernel's tile
/// shape, the data transforms per value (the forward's input transform once per c_out block)
/// and the weight transform per value, against the direct kernel's FLOPs. On ResNet34 at
/// batch 32 it picks F4 for layers 1–3 at 128×171 and layers 1–2 at 64×85; on 4×6 planes F2
/// for forward and backward-data and F4x3 for backward-weight (whose dU per tile point is
/// summed over fewer tiles); on layer 4's 2×3 plane at 64×85 direct for forward and
/// backward-data and F2x3 (the whole plane in one tile) for backward-weight; and direct for
/// layer 4 at batch 1 (the weight transform costs more than the convolution).
/// [`Pass::Inference`] (weights transformed once and kept) follows the forward where that
/// holds U within 2.5× the weights or is modelled clearly faster than the best tile that does;
/// where the forward is direct (layer 4 at 64×85) it models the bounded tiles without the weight
/// transform (F2x3 there, on the 8×32 kernel that suits its 32 tiles).
pub fn choose(g: &Conv2dGeom, pass: Pass) -> Option<Tile> {
    if !supports(g) || g.n == 0 || g.c_in == 0 || g.c_out == 0 {
        return None;
    }
    if pass == Pass::Inference {
        // Inference keeps every layer's transformed weights for the whole run, so it bounds
        // them: U at most 2.5× the weights (F(2×2) and F(2×3) hold 1.8× and 2.2×, F(4×3) 3.3×,
        // F(4×4) 4×). It runs the training forward's tile where that is within the bound,
        // holds at most 4 MiB (layers 1–2), or is modelled at least 1.4× faster than the best
        // tile within the bound (F4 on layer 3's 8×11 plane: 1.5–1.8×); otherwise the best
        // bounded tile (AVX2's F4x3 on layer 3's 4×6 plane at 64×85, modelled 1.33× F2x3's
        // speed and measured no faster, held 3.3× the weights: +29 MB over F2x3). Where the
        // forward is direct (the weight transform per call is what made Winograd lose: layer 4
        // at 64×85 on AVX-512), it takes the bounded tile that pays once the weights are
        // transformed once.
        let bounded = |t: Tile| 2 * t.points() <= 5 * 9;
        let inference_cost = |t: Tile| modelled_ns(g, pass, Some(t));
        let direct = modelled_ns(g, pass, None);
        let best_bounded = Tile::ALL
            .into_iter()
            .filter(|&t| bounded(t))
            .map(|t| (t, inference_cost(t)))
            .filter(|&(_, c)| c < direct)
            .min_by(|a, b| a.1.total_cmp(&b.1));
        return match (choose(g, Pass::Forward), best_bounded) {
            (Some(t), Some((b, cb)))
                if !bounded(t)
                    && t.points() * g.c_in * g.c_out * 4 > 4 << 20
                    && inference_cost(t) * 1.4 > cb =>
            {
                Some(b)
            }
            (Some(t), _) => Some(t),
            (None, b) => b.map(|(t, _)| t),
        };
    }
    let direct = modelled_ns(g, pass, None);
    Tile::ALL
        .into_iter()
        .map(|t| (t, modelled_ns(g, pass, Some(t))))
        .filter(|&(_, c)| c < direct)
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(t, _)| t)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testdata::{conv3x3, RESNET34_3X3_128X171, RESNET34_3X3_64X85};

    /// `benches/winograd_fit.py` fits the 16-tile factor on [`modelled_terms`]: they must add
    /// up to [`modelled_ns`], the data term scaled exactly where the 16-tile build runs (never
    /// in backward-weight, whose transforms keep 8 channels).
    #[test]
    fn modelled_terms_add_up_to_the_model() {
        for (c, h, w) in RESNET34_3X3_128X171.into_iter().chain(RESNET34_3X3_64X85) {
            for n in [1, 32] {
                let g = conv3x3(n, c, (h, w), c, (1, 1));
                for pass in [
                    Pass::Forward,
                    Pass::BackwardData,
                    Pass::BackwardWeight,
                    Pass::Inference,
                ] {
                    for tile in Tile::ALL {
                        let ([gemm, data, weights], wide) = modelled_terms(&g, pass, tile);
                        let f = if wide {
                            model::WIDE_TRANSFORM_FACTOR
                        } else {
                            1.0
                        };
                        let sum = gemm + data * f + weights;
                        let ns = modelled_ns(&g, pass, Some(tile));
                        assert!((sum - ns).abs() <= 1e-9 * ns, "{g:?} {pass:?} {tile:?}");
                        assert!(!(wide && pass == Pass::BackwardWeight));
                        assert_eq!(pass == Pass::Inference, weights == 0.0);
                    }
                }
            }
        }
    }
}
