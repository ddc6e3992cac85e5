//! What the convolution kernels share, below all of them: the CHW [`Shape`], the
//! [`Conv`] layer with its packed forms, the channel block width and the output pointer
//! the kernels write through. `ops` dispatches a `Conv` to `depthwise`, `direct` or
//! GEMM; those import only this module, never `ops` or one another's callers.

use super::spec::Activation;

/// Channels per block: one AVX register of f32.
pub const LANES: usize = 8;

/// The largest depthwise kernel (taps) the direct kernel (`depthwise`)
/// handles; larger ones go through im2col and GEMM.
pub const MAX_TAPS: usize = 49;

/// A CHW shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub struct Shape {
    pub c: usize,
    pub h: usize,
    pub w: usize,
}

impl Shape {
    pub fn len(&self) -> usize {
        self.c * self.h * self.w
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn plane(&self) -> usize {
        self.h * self.w
    }
}

impl std::fmt::Display for Shape {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}x{}x{}", self.c, self.h, self.w)
    }
}

/// A convolution with its (batch-norm folded) weights.
#[derive(Debug, Clone)]
pub struct Conv {
    pub in_c: usize,
    pub out_c: usize,
    pub kh: usize,
    pub kw: usize,
    pub sh: usize,
    pub sw: usize,
    /// top, left, bottom, right
    pub pad: [usize; 4],
    pub groups: usize,
    /// `[out_c, in_c / groups, kh, kw]`, row-major: each output channel's filter is one
    /// GEMM row.
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
    pub act: Activation,
    /// Depthwise only: the weights and bias as vectors over blocks of 8 channels
    /// (`depthwise::pack_taps`), packed once at build.
    pub(crate) taps: Vec<[f32; LANES]>,
    /// Where the direct kernel runs it: its taps and weights, packed once at build for
    /// the input shape the network was built for.
    pub(crate) direct: Option<Box<Direct>>,
}

impl Conv {
    pub fn out_shape(&self, x: Shape) -> Shape {
        Shape {
            c: self.out_c,
            h: (x.h + self.pad[0] + self.pad[2] - self.kh) / self.sh + 1,
            w: (x.w + self.pad[1] + self.pad[3] - self.kw) / self.sw + 1,
        }
    }

    pub(crate) fn is_depthwise(&self) -> bool {
        self.groups > 1 && self.groups == self.in_c && self.groups == self.out_c && self.kh * self.kw <= MAX_TAPS
    }

    pub(crate) fn is_pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.sh == 1 && self.sw == 1 && self.pad == [0; 4]
    }
}

/// A convolution prepared for the direct kernel, for the input shape it was built for.
#[derive(Debug, Clone)]
pub(crate) struct Direct {
    pub(super) input: Shape,
    pub(super) blocked: bool,
    /// The padded input's rows and columns.
    pub(super) rows: usize,
    pub(super) cols: usize,
    /// The tap offsets (floats from a tile's first position in its group's padded
    /// input), in the order the weights are packed.
    pub(super) taps: Vec<u32>,
    /// Per tile of 16 output channels, per tap, the 16 weights.
    pub(super) weights: Vec<f32>,
}

/// A layer's output, written by several threads at once at disjoint places (their
/// rows, channels or positions), each kernel justifying its writes where it makes them.
pub(crate) struct OutPtr(pub(crate) *mut f32);
// SAFETY: only used for disjoint writes, justified where they are made.
unsafe impl Sync for OutPtr {}
