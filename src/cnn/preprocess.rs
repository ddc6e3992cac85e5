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
    rgb_to_tensor_on(rgb, sw, sh, spec, out, 1);
}

/// [`rgb_to_tensor`] on up to `threads` threads, each a band of output rows (the same
/// values: each row is computed the same way wherever it is).
pub fn rgb_to_tensor_on(rgb: &[u8], sw: usize, sh: usize, spec: &InputSpec, out: &mut [f32], threads: usize) {
    let (dw, dh) = (spec.width, spec.height);
    debug_assert_eq!(rgb.len(), sw * sh * 3);
    debug_assert_eq!(out.len(), 3 * dw * dh);
    let plane = dw * dh;
    let (p0, rest) = out[..3 * plane].split_at_mut(plane);
    let (p1, p2) = rest.split_at_mut(plane);
    // Bands of at least 16 rows, so that a thread's work outweighs its hand-over.
    let band = dh.div_ceil(threads.max(1)).max(16) * dw;
    let run = |b: usize, planes: [&mut [f32]; 3]| rows_into(rgb, sw, sh, spec, b * band / dw, planes);
    if threads > 1 && plane > band {
        use rayon::prelude::*;
        let bands = p0.par_chunks_mut(band).zip(p1.par_chunks_mut(band)).zip(p2.par_chunks_mut(band));
        bands.enumerate().for_each(|(b, ((r, g), bl))| run(b, [r, g, bl]));
    } else {
        run(0, [p0, p1, p2]);
    }
}

/// Output rows `y_first ..` (as many as `planes` hold, each a run of whole rows of one
/// channel) of the resize.
fn rows_into(rgb: &[u8], sw: usize, sh: usize, spec: &InputSpec, y_first: usize, mut planes: [&mut [f32]; 3]) {
    let (dw, dh) = (spec.width, spec.height);
    let order: [usize; 3] = match spec.channel_order {
        ChannelOrder::Rgb => [0, 1, 2],
        ChannelOrder::Bgr => [2, 1, 0],
    };
    let inv = [1.0 / spec.std[0], 1.0 / spec.std[1], 1.0 / spec.std[2]];
    let fx = sw as f32 / dw as f32;
    let fy = sh as f32 / dh as f32;
    let rows_out = planes[0].len() / dw;
    SCRATCH.with_borrow_mut(|Scratch { taps, rows, held }| {
        // Column taps are the same for every row: byte offsets of the two source
        // pixels and the weight of the second.
        taps.clear();
        taps.extend((0..dw).map(|x| {
            let (x0, x1, wx) = tap(x, fx, sw);
            (3 * x0, 3 * x1, wx)
        }));
        // Two source rows resized horizontally, per output channel (`[slot][c][dw]`):
        // consecutive output rows mostly read the same two source rows, so each is
        // resized once instead of once per output row, and the vertical blend runs on
        // contiguous floats.
        rows.resize(2 * 3 * dw, 0.0);
        *held = [usize::MAX; 2];
        for (i, y) in (y_first..y_first + rows_out).enumerate() {
            let (y0, y1, wy) = tap(y, fy, sh);
            for r in [y0, y1] {
                if held.contains(&r) {
                    continue;
                }
                let slot = if held[0] != y0 && held[0] != y1 { 0 } else { 1 };
                let src = &rgb[r * sw * 3..(r + 1) * sw * 3];
                let dst = &mut rows[slot * 3 * dw..(slot + 1) * 3 * dw];
                for (c, &src_ch) in order.iter().enumerate() {
                    for (o, &(a, b, wx)) in dst[c * dw..(c + 1) * dw].iter_mut().zip(taps.iter()) {
                        *o = src[a + src_ch] as f32 * (1.0 - wx) + src[b + src_ch] as f32 * wx;
                    }
                }
                held[slot] = r;
            }
            let slot = |r: usize| if held[0] == r { 0 } else { 1 };
            let (top, bot) = (&rows[slot(y0) * 3 * dw..][..3 * dw], &rows[slot(y1) * 3 * dw..][..3 * dw]);
            for (c, plane) in planes.iter_mut().enumerate() {
                let (mean, inv) = (spec.mean[c], inv[c]);
                let dst = &mut plane[i * dw..(i + 1) * dw];
                for ((o, &t), &b) in dst.iter_mut().zip(&top[c * dw..(c + 1) * dw]).zip(&bot[c * dw..(c + 1) * dw]) {
                    *o = (t * (1.0 - wy) + b * wy - mean) * inv;
                }
            }
        }
    });
}

/// What a resize keeps from frame to frame, so that it allocates nothing.
#[derive(Default)]
struct Scratch {
    /// Column taps of the last resize.
    taps: Vec<(usize, usize, f32)>,
    /// Two horizontally resized source rows, and which source rows they are.
    rows: Vec<f32>,
    held: [usize; 2],
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::new(Scratch::default());
}

/// The two source samples and the weight of the second for destination index `d`.
fn tap(d: usize, scale: f32, len: usize) -> (usize, usize, f32) {
    let s = ((d as f32 + 0.5) * scale - 0.5).max(0.0);
    let i0 = (s.floor() as usize).min(len - 1);
    let i1 = (i0 + 1).min(len - 1);
    (i0, i1, s - i0 as f32)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The resize pixel by pixel, as the formula reads: the fast path must give the
    /// same bits.
    fn naive(rgb: &[u8], sw: usize, sh: usize, spec: &InputSpec) -> Vec<f32> {
        let (dw, dh) = (spec.width, spec.height);
        let order = match spec.channel_order {
            ChannelOrder::Rgb => [0, 1, 2],
            ChannelOrder::Bgr => [2, 1, 0],
        };
        let mut out = vec![0f32; 3 * dw * dh];
        for c in 0..3 {
            for y in 0..dh {
                let (y0, y1, wy) = tap(y, sh as f32 / dh as f32, sh);
                for x in 0..dw {
                    let (x0, x1, wx) = tap(x, sw as f32 / dw as f32, sw);
                    let px = |yy: usize, xx: usize| rgb[(yy * sw + xx) * 3 + order[c]] as f32;
                    let top = px(y0, x0) * (1.0 - wx) + px(y0, x1) * wx;
                    let bot = px(y1, x0) * (1.0 - wx) + px(y1, x1) * wx;
                    out[(c * dh + y) * dw + x] = (top * (1.0 - wy) + bot * wy - spec.mean[c]) * (1.0 / spec.std[c]);
                }
            }
        }
        out
    }

    #[test]
    fn resize_matches_the_per_pixel_formula_bit_for_bit() {
        let mut seed = 7u32;
        for (sw, sh, dw, dh, order) in [
            (192, 144, 227, 227, ChannelOrder::Bgr),
            (640, 480, 224, 224, ChannelOrder::Rgb),
            (224, 224, 224, 224, ChannelOrder::Rgb),
            (5, 3, 17, 11, ChannelOrder::Rgb),
            (1, 1, 4, 3, ChannelOrder::Bgr),
            (301, 97, 64, 200, ChannelOrder::Rgb),
        ] {
            let rgb: Vec<u8> = (0..sw * sh * 3)
                .map(|_| {
                    seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                    (seed >> 24) as u8
                })
                .collect();
            let spec = InputSpec {
                height: dh,
                width: dw,
                channel_order: order,
                mean: [123.7, 116.3, 103.5],
                std: [58.4, 57.1, 57.4],
            };
            let want = naive(&rgb, sw, sh, &spec);
            // One thread, and bands of rows on two and three (the last band shorter).
            for threads in [1, 2, 3] {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
                let mut out = vec![0f32; 3 * dw * dh];
                pool.install(|| rgb_to_tensor_on(&rgb, sw, sh, &spec, &mut out, threads));
                let differ = out.iter().zip(&want).filter(|(a, b)| a.to_bits() != b.to_bits()).count();
                assert_eq!(differ, 0, "{sw}x{sh} -> {dw}x{dh} on {threads} threads: {differ} values differ");
            }
        }
    }
}
