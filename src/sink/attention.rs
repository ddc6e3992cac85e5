//! Attention heatmaps: where the network looked. The selected regions of each layer,
//! weighted by energy, are summed over their boxes on the feature grid, upsampled to
//! the image and blended over it as a colour map.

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

/// The "turbo"-like colour of `t` in 0..1 (blue, cyan, yellow, red).
fn colour(t: f32) -> [f32; 3] {
    let c = |x: f32| (1.5 - (4.0 * t - x).abs()).clamp(0.0, 1.0);
    [c(3.0), c(2.0), c(1.0)]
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
            self.grid.clear();
            self.grid.resize(s.h * s.w, 0.0);
            for r in &l.regions {
                let [y0, x0, y1, x1] = r.bbox.map(|v| v as usize);
                for y in y0..y1.min(s.h) {
                    for x in x0..x1.min(s.w) {
                        self.grid[y * s.w + x] += r.energy;
                    }
                }
            }
            let max = self.grid.iter().fold(0f32, |m, v| m.max(*v));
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
        out.clear();
        let enc = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut *out, 80);
        image::ImageEncoder::write_image(
            enc,
            &self.rgb,
            frame.width as u32,
            frame.height as u32,
            image::ExtendedColorType::Rgb8,
        )
        .map_err(|e| Error::Invalid(format!("cannot encode attention heatmap: {e}")))
    }
}
