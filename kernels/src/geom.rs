//! The geometry of a convolution and of a pooling: shapes, output sizes, buffer lengths.

/// Geometry of a 2-D convolution: no bias, dilation 1, groups 1.
///
/// Buffers: `x: [n, c_in, h, w]`, `w: [c_out, c_in, kh, kw]`, `y: [n, c_out, out_h, out_w]`,
/// all NCHW contiguous.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv2dGeom {
    pub n: usize,
    pub c_in: usize,
    pub h: usize,
    pub w: usize,
    pub c_out: usize,
    pub kh: usize,
    pub kw: usize,
    pub sh: usize,
    pub sw: usize,
    pub ph: usize,
    pub pw: usize,
}

/// Output length of a sliding window (floor mode, as PyTorch). Panics on an empty output.
fn window_out(len: usize, k: usize, s: usize, p: usize, what: &str) -> usize {
    assert!(s >= 1, "{what}: stride must be >= 1");
    assert!(k >= 1, "{what}: kernel size must be >= 1");
    let padded = len + 2 * p;
    assert!(
        padded >= k,
        "{what}: padded input {padded} is smaller than the kernel {k}"
    );
    (padded - k) / s + 1
}

impl Conv2dGeom {
    pub fn out_h(&self) -> usize {
        window_out(self.h, self.kh, self.sh, self.ph, "conv2d height")
    }

    pub fn out_w(&self) -> usize {
        window_out(self.w, self.kw, self.sw, self.pw, "conv2d width")
    }

    /// Floating-point operations of the forward pass: 2 per multiply-accumulate.
    /// Backward-data and backward-weight perform the same count.
    pub fn flops(&self) -> f64 {
        2.0 * self.n as f64
            * self.c_out as f64
            * (self.out_h() * self.out_w()) as f64
            * (self.c_in * self.kh * self.kw) as f64
    }

    /// Elements of `x`.
    pub fn x_len(&self) -> usize {
        self.n * self.c_in * self.h * self.w
    }

    /// Elements of `w`.
    pub fn w_len(&self) -> usize {
        self.c_out * self.c_in * self.kh * self.kw
    }

    /// Elements of `y`.
    pub fn y_len(&self) -> usize {
        self.n * self.c_out * self.out_h() * self.out_w()
    }

    /// Panics unless the three buffers have exactly the lengths this geometry implies.
    pub(crate) fn check_lens(&self, x: usize, w: usize, y: usize, names: [&str; 3]) {
        assert_eq!(
            x,
            self.x_len(),
            "conv2d: {} has wrong length for {:?}",
            names[0],
            self
        );
        assert_eq!(
            w,
            self.w_len(),
            "conv2d: {} has wrong length for {:?}",
            names[1],
            self
        );
        assert_eq!(
            y,
            self.y_len(),
            "conv2d: {} has wrong length for {:?}",
            names[2],
            self
        );
    }
}

/// Geometry of a square-window 2-D max pooling (floor mode, dilation 1).
///
/// Buffers: `x: [n, c, h, w]`, `y` and `argmax: [n, c, out_h, out_w]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Pool2dGeom {
    pub n: usize,
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub k: usize,
    pub s: usize,
    pub p: usize,
}

impl Pool2dGeom {
    pub fn out_h(&self) -> usize {
        window_out(self.h, self.k, self.s, self.p, "pool2d height")
    }

    pub fn out_w(&self) -> usize {
        window_out(self.w, self.k, self.s, self.p, "pool2d width")
    }

    pub(crate) fn check_lens(&self, x: usize, y: usize, names: [&str; 2]) {
        let xl = self.n * self.c * self.h * self.w;
        let yl = self.n * self.c * self.out_h() * self.out_w();
        assert_eq!(
            x, xl,
            "pool2d: {} has wrong length for {:?}",
            names[0], self
        );
        assert_eq!(
            y, yl,
            "pool2d: {} has wrong length for {:?}",
            names[1], self
        );
    }
}

/// `argmax` value for a window that lies wholly in the padding (possible only when the
/// padding is at least the kernel size): the output is `-inf` and receives no gradient.
pub const NO_ARGMAX: u32 = u32::MAX;
