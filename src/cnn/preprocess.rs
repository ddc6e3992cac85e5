//! Image to input tensor: bilinear resize of the whole image (no crop, aspect ratio not
//! kept), channel order, mean and scale, written straight into the network's input
//! buffer.

use super::spec::{ChannelOrder, InputSpec};

/// Resizes an interleaved RGB8 image of `sw` x `sh` into the CHW tensor `out` of
/// `spec.height` x `spec.width`, normalised as `spec` says.
///
/// Sampling uses pixel centres (`src = (dst + 0.5) * scale - 0.5`, clamped), as
/// OpenCV's and Caffe's bilinear resizes do.
pub fn rgb_to_tensor(rgb: &[u8], sw: usize, sh: usize, spec: &InputSpec, out: &mut [f32]) {
    let (dw, dh) = (spec.width, spec.height);
    debug_assert_eq!(rgb.len(), sw * sh * 3);
    debug_assert_eq!(out.len(), 3 * dw * dh);
    let order: [usize; 3] = match spec.channel_order {
        ChannelOrder::Rgb => [0, 1, 2],
        ChannelOrder::Bgr => [2, 1, 0],
    };
    let inv = [1.0 / spec.std[0], 1.0 / spec.std[1], 1.0 / spec.std[2]];
    let fx = sw as f32 / dw as f32;
    let fy = sh as f32 / dh as f32;
    let plane = dw * dh;
    for y in 0..dh {
        let (y0, y1, wy) = tap(y, fy, sh);
        for x in 0..dw {
            let (x0, x1, wx) = tap(x, fx, sw);
            let p = |yy: usize, xx: usize, ch: usize| rgb[(yy * sw + xx) * 3 + ch] as f32;
            for (c, &src_ch) in order.iter().enumerate() {
                let top = p(y0, x0, src_ch) * (1.0 - wx) + p(y0, x1, src_ch) * wx;
                let bot = p(y1, x0, src_ch) * (1.0 - wx) + p(y1, x1, src_ch) * wx;
                let v = top * (1.0 - wy) + bot * wy;
                out[c * plane + y * dw + x] = (v - spec.mean[c]) * inv[c];
            }
        }
    }
}

/// The two source samples and the weight of the second for destination index `d`.
fn tap(d: usize, scale: f32, len: usize) -> (usize, usize, f32) {
    let s = ((d as f32 + 0.5) * scale - 0.5).max(0.0);
    let i0 = (s.floor() as usize).min(len - 1);
    let i1 = (i0 + 1).min(len - 1);
    (i0, i1, s - i0 as f32)
}
