//! A Winograd convolution's plan (microkernel, geometry, tile) and the geometries the
//! transforms handle.

use super::tiles::Tile;
use crate::geom::Conv2dGeom;
use crate::micro::Micro;

/// One Winograd convolution: the microkernel its GEMMs run on, the geometry and the tile.
/// Its methods are the passes (in `forward`, `backward_weight` and `weights`); [`super::forward()`],
/// [`super::backward_data`] and [`super::backward_weight()`] run them on the active microkernel.
#[derive(Clone, Copy)]
pub struct Plan<'a> {
    pub(super) micro: &'a Micro,
    pub(super) g: &'a Conv2dGeom,
    pub(super) tile: Tile,
}

impl<'a> Plan<'a> {
    /// Panics unless [`supports`]`(g)`.
    pub fn new(micro: &'a Micro, g: &'a Conv2dGeom, tile: Tile) -> Self {
        assert!(supports(g), "winograd: unsupported geometry {g:?}");
        Plan { micro, g, tile }
    }
}

/// Whether the Winograd kernels handle `g`: a 3×3 kernel, stride 1, padding at most 2 on each
/// side (backward-data pads `dy` by `2 - p`), and at least one output pixel.
pub fn supports(g: &Conv2dGeom) -> bool {
    g.kh == 3
        && g.kw == 3
        && g.sh == 1
        && g.sw == 1
        && g.ph <= 2
        && g.pw <= 2
        && g.h + 2 * g.ph >= 3
        && g.w + 2 * g.pw >= 3
}
