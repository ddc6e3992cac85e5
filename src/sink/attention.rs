//! Attention heatmaps: where the network looked. The selected regions of each layer,
//! weighted by energy, are summed over their boxes on the feature grid, upsampled to
//! the image and blended over it as a colour map. The MCAP heatmaps and the Rerun
//! attention layers share the grid, the colour map and the JPEG encoder defined here.

use crate::cnn::Shape;
use crate::error::{Error, Result};
use crate::regions::LayerRegions;
use crate::source::Frame;

/// Reusable buffers for rendering heatmaps.
#[derive(Debug, Default)]
pub struct AttentionRenderer {
    grid: Vec<f32>,
    heat: Vec<f32>,
    rgb: Vec<u8>,
}

/// The "turbo"-like colour of `t` in 0..1 (blue, cyan, yellow, red), channels in 0..1.
pub fn colour(t: f32) -> [f32; 3] {
    let c = |x: f32| (1.5 - (4.0 * t - x).abs()).clamp(0.0, 1.0);
    [c(3.0), c(2.0), c(1.0)]
}

/// [`colour`] as 8-bit RGB.
pub fn colour8(t: f32) -> [u8; 3] {
    colour(t).map(|c| (c * 255.0) as u8)
}

/// The attention of one layer on its feature grid (`shape.h x shape.w`, into `grid`):
/// each selected region adds its energy over its box. Returns the grid's maximum.
pub fn grid(layer: &LayerRegions, shape: Shape, grid: &mut Vec<f32>) -> f32 {
    grid.clear();
    grid.resize(shape.h * shape.w, 0.0);
    for r in &layer.regions {
        let [y0, x0, y1, x1] = r.bbox.map(|v| v as usize);
        for y in y0..y1.min(shape.h) {
            for x in x0..x1.min(shape.w) {
                grid[y * shape.w + x] += r.energy;
            }
        }
    }
    grid.iter().fold(0f32, |m, v| m.max(*v))
}

/// Encodes RGB8 pixels as a JPEG (quality 80) into `out`.
pub fn encode_jpeg(rgb: &[u8], width: usize, height: usize, out: &mut Vec<u8>) -> Result<()> {
    out.clear();
    let enc = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut *out, 80);
    image::ImageEncoder::write_image(enc, rgb, width as u32, height as u32, image::ExtendedColorType::Rgb8)
        .map_err(|e| Error::Encode { what: "JPEG image", reason: e.to_string() })
}

impl AttentionRenderer {
    pub fn new() -> Self {
        Self::default()
    }

    /// Per-pixel attention in 0..1 at the frame's size, from the regions of `layers`
    /// (with their feature-map shapes). Several layers are averaged.
    pub fn heat(&mut self, frame: &Frame, layers: &[&LayerRegions], shapes: &[Shape]) -> &[f32] {
        let (w, h) = (frame.width, frame.height);
        self.heat.clear();
        self.heat.resize(w * h, 0.0);
        for (l, s) in layers.iter().zip(shapes) {
            let max = grid(l, *s, &mut self.grid);
            if max <= 0.0 {
                continue;
            }
            let inv = 1.0 / (max * layers.len() as f32);
            // Bilinear sampling of the grid at pixel centres.
            for py in 0..h {
                let gy = ((py as f32 + 0.5) * s.h as f32 / h as f32 - 0.5).clamp(0.0, (s.h - 1) as f32);
                let (y0, fy) = (gy.floor() as usize, gy.fract());
                let y1 = (y0 + 1).min(s.h - 1);
                for px in 0..w {
                    let gx = ((px as f32 + 0.5) * s.w as f32 / w as f32 - 0.5).clamp(0.0, (s.w - 1) as f32);
                    let (x0, fx) = (gx.floor() as usize, gx.fract());
                    let x1 = (x0 + 1).min(s.w - 1);
                    let g = |y: usize, x: usize| self.grid[y * s.w + x];
                    let v = (g(y0, x0) * (1.0 - fx) + g(y0, x1) * fx) * (1.0 - fy)
                        + (g(y1, x0) * (1.0 - fx) + g(y1, x1) * fx) * fy;
                    self.heat[py * w + px] += v * inv;
                }
            }
        }
        &self.heat
    }

    /// Blends the heat of `layers` over the frame and encodes it as JPEG into `out`.
    pub fn render_jpeg(
        &mut self,
        frame: &Frame,
        layers: &[&LayerRegions],
        shapes: &[Shape],
        out: &mut Vec<u8>,
    ) -> Result<()> {
        self.heat(frame, layers, shapes);
        self.rgb.clear();
        self.rgb.reserve(frame.rgb.len());
        for (px, &t) in frame.rgb.chunks_exact(3).zip(&self.heat) {
            let c = colour(t);
            let a = 0.75 * t;
            for ch in 0..3 {
                let v = px[ch] as f32 * (1.0 - a) + 255.0 * c[ch] * a;
                self.rgb.push(v.round().clamp(0.0, 255.0) as u8);
            }
        }
        encode_jpeg(&self.rgb, frame.width, frame.height, out)
    }
}
