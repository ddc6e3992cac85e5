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
    TAPS.with_borrow_mut(|taps| {
        // Column taps are the same for every row: byte offsets of the two source
        // pixels and the weight of the second.
        taps.clear();
        taps.extend((0..dw).map(|x| {
            let (x0, x1, wx) = tap(x, fx, sw);
            (3 * x0, 3 * x1, wx)
        }));
        for y in 0..dh {
            let (y0, y1, wy) = tap(y, fy, sh);
            let (r0, r1) = (&rgb[y0 * sw * 3..(y0 + 1) * sw * 3], &rgb[y1 * sw * 3..(y1 + 1) * sw * 3]);
            for (c, &src_ch) in order.iter().enumerate() {
                let (mean, inv) = (spec.mean[c], inv[c]);
                let dst = &mut out[c * plane + y * dw..c * plane + (y + 1) * dw];
                for (o, &(a, b, wx)) in dst.iter_mut().zip(taps.iter()) {
                    let top = r0[a + src_ch] as f32 * (1.0 - wx) + r0[b + src_ch] as f32 * wx;
                    let bot = r1[a + src_ch] as f32 * (1.0 - wx) + r1[b + src_ch] as f32 * wx;
                    *o = (top * (1.0 - wy) + bot * wy - mean) * inv;
                }
            }
        }
    });
}

thread_local! {
    /// Column taps of the last resize, reused frame after frame.
    static TAPS: std::cell::RefCell<Vec<(usize, usize, f32)>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// The two source samples and the weight of the second for destination index `d`.
fn tap(d: usize, scale: f32, len: usize) -> (usize, usize, f32) {
    let s = ((d as f32 + 0.5) * scale - 0.5).max(0.0);
    let i0 = (s.floor() as usize).min(len - 1);
    let i1 = (i0 + 1).min(len - 1);
    (i0, i1, s - i0 as f32)
}
