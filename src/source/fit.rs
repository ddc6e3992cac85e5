//! Decoding for the size the model needs. A camera frame (720p to 1200p) is four to
//! thirty times the pixels of the CNN's input; decoded whole, a 1080p JPEG costs about
//! what the CNN costs, and the CNN's bilinear resize of it aliases (it reads only the
//! 2x2 pixels around each output pixel: the region features moved 5-6%, the descriptors
//! 16-18%, against an exact area resize; docs/performance.md).
//!
//! So a frame more than twice the input in a direction is reduced while it is decoded:
//! - a JPEG is decoded in the DCT domain at the smallest of 1/4 and 1/2 that still
//!   covers the input (libjpeg-turbo's scaled decoding: the IDCT of the lowest
//!   coefficients, a local average; the Huffman decoding, most of the cost, stays, so
//!   a 1080p frame takes 0.6-0.8 of a full decode, and no full-size image is made);
//! - what is still more than twice the input goes through an antialiasing filter
//!   (`fast_image_resize`'s tent convolution, SIMD) to the least size that covers the
//!   input, aspect ratio kept;
//! - raw images (`sensor_msgs/Image`) are filtered in their own pixel layout, and only
//!   the small result is converted to RGB: no full-size RGB copy.
//!
//! The CNN stage's bilinear resize does the rest. Frames at most twice the input in both
//! directions (the sample drive, nordland-dev, the golden frames) take none of these
//! steps and decode bit for bit as before.

use std::cell::RefCell;

use fast_image_resize::images::{Image, ImageRef};
use fast_image_resize::{FilterType, PixelType, ResizeAlg, ResizeOptions, Resizer};

/// The size the consumer of the pixels needs: the CNN's input. A decoder reduces an image
/// larger than about twice this towards it, never below it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Fit {
    pub width: usize,
    pub height: usize,
}

impl Fit {
    /// The size an image of `w x h` is reduced to. An image more than twice the input in
    /// a direction is reduced by the least factor that still covers the input in both
    /// directions, keeping its aspect ratio (the review's pictures and heatmaps are not
    /// squashed), except that no direction is left above twice the input (where the
    /// CNN's bilinear resize would skip source pixels) or grown.
    pub fn target(self, w: usize, h: usize) -> (usize, usize) {
        if self.width == 0 || self.height == 0 || (w <= 2 * self.width && h <= 2 * self.height) {
            return (w, h);
        }
        let s = (self.width as f64 / w as f64).max(self.height as f64 / h as f64);
        let reduce = |n: usize, to: usize| n.min(((n as f64 * s).round() as usize).clamp(to, 2 * to));
        (reduce(w, self.width), reduce(h, self.height))
    }

    /// Whether an image of `w x h` is reduced at all.
    pub fn reduces(self, w: usize, h: usize) -> bool {
        self.target(w, h) != (w, h)
    }

    /// The DCT scale denominator (1, 2 or 4) to decode a `w x h` JPEG at: the largest
    /// whose output (libjpeg rounds up) still covers the input in both directions. Not 8:
    /// 1/8 keeps the DC coefficients alone (chroma at 1/16 of the size in 4:2:0) and
    /// measured 3.6 levels from an exact area resize of the full decode, against 1.7 at
    /// 1/4, for 0.5 ms less of a 1080p decode's 6 (Huffman decoding costs the same).
    pub fn jpeg_denominator(self, w: usize, h: usize) -> usize {
        [4, 2].into_iter().find(|&d| w.div_ceil(d) >= self.width && h.div_ceil(d) >= self.height).unwrap_or(1)
    }
}

thread_local! {
    // Decode workers are long-lived threads: the resizer's buffers, the decompressor and
    // a full- or DCT-scaled-size scratch image are kept per thread, so reducing a frame
    // allocates nothing in steady state.
    static RESIZER: RefCell<Resizer> = RefCell::new(Resizer::new());
    static SCRATCH: RefCell<Vec<u8>> = const { RefCell::new(Vec::new()) };
    static TURBO: RefCell<Option<turbojpeg::Decompressor>> = const { RefCell::new(None) };
}

/// Area-filters `src` (`sw x sh` pixels of `pixel`, rows contiguous) to `dw x dh` into
/// `out` (resized to fit).
pub(super) fn area(
    src: &[u8],
    (sw, sh): (usize, usize),
    pixel: PixelType,
    (dw, dh): (usize, usize),
    out: &mut Vec<u8>,
) -> Result<(), String> {
    area_of(src, (sw, sh), None, pixel, (dw, dh), out)
}

/// [`area`] of the part `crop` (left, top, width, height, in source pixels, fractional
/// where a DCT-scaled decode's last row or column stands for less than a whole one).
pub(super) fn area_of(
    src: &[u8],
    (sw, sh): (usize, usize),
    crop: Option<[f64; 4]>,
    pixel: PixelType,
    (dw, dh): (usize, usize),
    out: &mut Vec<u8>,
) -> Result<(), String> {
    let fail = |e: &dyn std::fmt::Display| format!("cannot reduce a {sw}x{sh} image to {dw}x{dh}: {e}");
    let src = ImageRef::new(sw as u32, sh as u32, src, pixel).map_err(|e| fail(&e))?;
    out.resize(dw * dh * pixel.size(), 0);
    let mut dst = Image::from_slice_u8(dw as u32, dh as u32, out, pixel).map_err(|e| fail(&e))?;
    // A tent (bilinear) convolution whose support grows with the reduction: Pillow's and
    // torchvision's antialiased resize. The box convolution weighs the source pixels
    // whose centres fall in the output pixel, whole (no partial weights), and where the
    // reduction is small (the last step after a DCT scale) it picks pixels as nearest
    // neighbour does: 2.8 levels from an exact area resize of a 1080p frame where the
    // tent is 1.7. Alpha and padding channels are plain channels here.
    let mut options = ResizeOptions::new().resize_alg(ResizeAlg::Convolution(FilterType::Bilinear)).use_alpha(false);
    if let Some([left, top, width, height]) = crop {
        options = options.crop(left, top, width, height);
    }
    RESIZER.with_borrow_mut(|r| r.resize(&src, &mut dst, &options)).map_err(|e| fail(&e))
}

/// Reduces the RGB8 `w x h` image in `rgb` to `fit`'s target in place (through the
/// thread's scratch buffer). Returns the new size; an image that needs no reduction is
/// left untouched.
pub(super) fn reduce_rgb(rgb: &mut Vec<u8>, (w, h): (usize, usize), fit: Fit) -> Result<(usize, usize), String> {
    let target = fit.target(w, h);
    if target == (w, h) {
        return Ok(target);
    }
    SCRATCH.with_borrow_mut(|scratch| {
        std::mem::swap(rgb, scratch);
        let res = area(&scratch[..w * h * 3], (w, h), PixelType::U8x3, target, rgb);
        res.map(|()| target)
    })
}

/// Reduces the RGB8 `w x h` image `rgb` towards `fit` into `out`, as the decode stage
/// reduces a raw image (the antialiasing filter to [`Fit::target`]); returns the size of
/// `out`, which is a copy of `rgb` where the image is at most twice the input. For
/// callers that bring decoded pixels of their own (the Python bindings' encoder), so
/// that a camera-size frame gets the CLI's numerics.
pub fn reduce(rgb: &[u8], (w, h): (usize, usize), fit: Fit, out: &mut Vec<u8>) -> Result<(usize, usize), String> {
    let target = fit.target(w, h);
    if target == (w, h) {
        out.clear();
        out.extend_from_slice(&rgb[..w * h * 3]);
        return Ok(target);
    }
    area(&rgb[..w * h * 3], (w, h), PixelType::U8x3, target, out).map(|()| target)
}

/// With the thread's scratch buffer.
pub(super) fn with_scratch<T>(f: impl FnOnce(&mut Vec<u8>) -> T) -> T {
    SCRATCH.with_borrow_mut(f)
}

/// A JPEG's size from its header (libjpeg-turbo's, which allocates nothing), as stored
/// (before any EXIF orientation); None where the header does not read.
pub(super) fn jpeg_size(data: &[u8]) -> Option<(usize, usize)> {
    TURBO.with_borrow_mut(|slot| {
        let tj = match slot {
            Some(tj) => tj,
            None => slot.insert(turbojpeg::Decompressor::new().ok()?),
        };
        tj.set_scaling_factor(turbojpeg::ScalingFactor::ONE).ok()?;
        tj.read_header(data).ok().map(|h| (h.width, h.height))
    })
}

/// Decodes a JPEG at 1/`denominator` of its size (libjpeg-turbo's DCT scaling) into
/// `out` as RGB8; returns the decoded size. Any error or warning of libjpeg-turbo is an
/// `Err`: the caller then decodes the frame as a small one, which reports a damaged
/// JPEG exactly as before.
pub(super) fn jpeg_scaled(data: &[u8], denominator: usize, out: &mut Vec<u8>) -> Result<(usize, usize), String> {
    TURBO.with_borrow_mut(|slot| {
        let tj = match slot {
            Some(tj) => tj,
            None => slot.insert(turbojpeg::Decompressor::new().map_err(|e| e.to_string())?),
        };
        let factor = turbojpeg::ScalingFactor::new(1, denominator);
        tj.set_scaling_factor(factor).map_err(|e| e.to_string())?;
        let header = tj.read_header(data).map_err(|e| e.to_string())?.scaled(factor);
        let (w, h) = (header.width, header.height);
        out.resize(w * h * 3, 0);
        let image = turbojpeg::Image {
            pixels: &mut out[..],
            width: w,
            pitch: w * 3,
            height: h,
            format: turbojpeg::PixelFormat::RGB,
        };
        tj.decompress(data, image).map_err(|e| e.to_string())?;
        Ok((w, h))
    })
}

/// The exact area resize of an RGB8 image: each output pixel the mean of the source area
/// it covers, partly covered pixels weighted by the part (OpenCV's INTER_AREA). Slow and
/// allocating: the reference that the filters are measured against (tests/messages.rs,
/// examples/hd_descriptors.rs), not a pipeline step.
pub fn area_exact(rgb: &[u8], (sw, sh): (usize, usize), (dw, dh): (usize, usize)) -> Vec<f64> {
    let spans = |n: usize, d: usize| -> Vec<Vec<(usize, f64)>> {
        let f = n as f64 / d as f64;
        (0..d)
            .map(|o| {
                let (a, b) = (o as f64 * f, (o + 1) as f64 * f);
                (a.floor() as usize..(b.ceil() as usize).min(n))
                    .map(|i| (i, ((i + 1) as f64).min(b) - (i as f64).max(a)))
                    .filter(|&(_, w)| w > 0.0)
                    .collect()
            })
            .collect()
    };
    let (xs, ys) = (spans(sw, dw), spans(sh, dh));
    let mut out = vec![0.0; dw * dh * 3];
    for (oy, ry) in ys.iter().enumerate() {
        for (ox, rx) in xs.iter().enumerate() {
            let (mut acc, mut total) = ([0.0f64; 3], 0.0);
            for &(y, wy) in ry {
                for &(x, wx) in rx {
                    let p = &rgb[(y * sw + x) * 3..][..3];
                    for (a, &v) in acc.iter_mut().zip(p) {
                        *a += wx * wy * f64::from(v);
                    }
                    total += wx * wy;
                }
            }
            for (o, a) in out[(oy * dw + ox) * 3..][..3].iter_mut().zip(acc) {
                *o = a / total;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::Fit;

    const IN: Fit = Fit { width: 224, height: 224 };

    #[test]
    fn only_frames_more_than_twice_the_input_are_reduced_and_never_below_it() {
        // The sample drive, nordland-dev: untouched.
        assert_eq!(IN.target(192, 144), (192, 144));
        assert_eq!(IN.target(64, 32), (64, 32));
        assert_eq!(IN.target(448, 448), (448, 448));
        assert!(!IN.reduces(448, 100));
        // The aspect ratio kept where it can be.
        assert_eq!(IN.target(1920, 1080), (398, 224));
        assert_eq!(IN.target(480, 270), (398, 224));
        assert_eq!(IN.target(1280, 720), (398, 224));
        assert_eq!(IN.target(1920, 1200), (358, 224));
        assert_eq!(IN.target(1000, 1000), (224, 224));
        assert_eq!(IN.target(500, 400), (280, 224));
        // Very wide: the long side to twice the input, the short one as it is.
        assert_eq!(IN.target(4000, 200), (448, 200));
        assert_eq!(IN.target(1921, 300), (448, 224));
        // DCT scales: 1080p at 1/4 (480x270), 720p at 1/2 (640x360), 1200p at 1/4.
        assert_eq!(IN.jpeg_denominator(1920, 1080), 4);
        assert_eq!(IN.jpeg_denominator(1280, 720), 2);
        assert_eq!(IN.jpeg_denominator(1920, 1200), 4);
        assert_eq!(IN.jpeg_denominator(1921, 1081), 4);
        assert_eq!(IN.jpeg_denominator(3840, 2160), 4);
        assert_eq!(IN.jpeg_denominator(896, 896), 4);
        assert_eq!(IN.jpeg_denominator(893, 893), 4);
        assert_eq!(IN.jpeg_denominator(892, 892), 2);
        // A dimension below the input: no DCT scaling at all.
        assert_eq!(IN.jpeg_denominator(4000, 200), 1);
        assert_eq!(IN.jpeg_denominator(1, 1), 1);
    }
}
