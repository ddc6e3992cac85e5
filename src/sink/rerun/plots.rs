//! The recording's drawn plots: the similarity matrix (max-pooled to a bounded size,
//! contrast-stretched, in a perceptual colour map, with the chosen path, the ground
//! truth and the current query over it) and the precision-recall curve with axes,
//! ticks and the AUC. Rerun 0.36 has no x-y plot, so the curve is drawn with 2D
//! primitives.

use rerun::{Color, RecordingStream};

use super::{rgb, rr_err};
use crate::error::Result;
use crate::eval::PrCurve;
use crate::matcher::Candidate;

/// The similarity matrix image is at most this many pixels a side.
pub const SIM_MAX: usize = 512;

const TRUTH: Color = rgb(255, 255, 255);
const PATH: Color = rgb(255, 40, 40);
const CURSOR: Color = rgb(255, 220, 0);

/// Max-pools one query's scores (one per reference) into `cols` cells.
pub fn pool_row(scores: &[f32], cols: usize, out: &mut Vec<f32>) {
    out.clear();
    out.resize(cols, f32::NEG_INFINITY);
    let n = scores.len().max(1);
    for (r, &s) in scores.iter().enumerate() {
        let c = &mut out[(r * cols / n).min(cols - 1)];
        *c = c.max(s);
    }
}

/// Max-pools an index's candidates (of `references`) into `cols` cells; the others stay
/// unknown (drawn black).
pub fn pool_candidates(candidates: &[Candidate], references: usize, cols: usize, out: &mut Vec<f32>) {
    out.clear();
    out.resize(cols, f32::NEG_INFINITY);
    let n = references.max(1);
    for c in candidates {
        let cell = &mut out[(c.reference * cols / n).min(cols - 1)];
        *cell = cell.max(c.score);
    }
}

/// The score matrix of the drive so far, queries down and references across.
pub struct SimMatrix {
    rows: usize,
    cols: usize,
    expected: usize,
    references: usize,
    cells: Vec<f32>,
    /// Per row: the column of the chosen match and of the ground truth.
    path: Vec<Option<f32>>,
    truth: Vec<Option<f32>>,
    lut: Vec<[u8; 3]>,
    scratch: Vec<f32>,
    rgb: Vec<u8>,
    jpeg: Vec<u8>,
    /// Whether any score arrived (an index gives none for most cells).
    any: bool,
}

impl SimMatrix {
    pub fn new(expected_queries: usize, references: usize) -> SimMatrix {
        let rows = expected_queries.clamp(1, SIM_MAX);
        let cols = references.clamp(1, SIM_MAX);
        let lut = (0..256)
            .map(|i| {
                let c = colorous::VIRIDIS.eval_continuous(i as f64 / 255.0);
                [c.r, c.g, c.b]
            })
            .collect();
        SimMatrix {
            rows,
            cols,
            expected: expected_queries.max(1),
            references: references.max(1),
            cells: vec![f32::NEG_INFINITY; rows * cols],
            path: vec![None; rows],
            truth: vec![None; rows],
            lut,
            scratch: Vec::new(),
            rgb: Vec::new(),
            jpeg: Vec::new(),
            any: false,
        }
    }

    /// The matrix's number of columns (pooled rows have this length).
    pub fn columns_for(references: usize) -> usize {
        references.clamp(1, SIM_MAX)
    }

    fn row(&self, seq: usize) -> usize {
        (seq * self.rows / self.expected).min(self.rows - 1)
    }

    fn col(&self, reference: usize) -> f32 {
        (reference * self.cols / self.references).min(self.cols - 1) as f32 + 0.5
    }

    /// Adds a query's pooled scores.
    pub fn add(&mut self, seq: usize, pooled: &[f32]) {
        let row = self.row(seq);
        for (cell, &s) in self.cells[row * self.cols..(row + 1) * self.cols].iter_mut().zip(pooled) {
            *cell = cell.max(s);
        }
        self.any = true;
    }

    /// Records a query's answer and its ground truth.
    pub fn answer(&mut self, seq: usize, best: usize, truth: Option<usize>) {
        let row = self.row(seq);
        self.path[row] = Some(self.col(best));
        self.truth[row] = truth.map(|t| self.col(t));
    }

    /// A line across the matrix at the current query.
    pub fn log_cursor(&self, rec: &RecordingStream, seq: usize) -> Result<()> {
        if !self.any {
            return Ok(());
        }
        let y = self.row(seq) as f32 + 0.5;
        rec.log(
            "eval/similarity/cursor",
            &rerun::LineStrips2D::new([[[0.0, y], [self.cols as f32, y]]])
                .with_colors([CURSOR])
                .with_radii([0.4])
                .with_draw_order(4.0),
        )
        .map_err(rr_err)
    }

    /// Logs the matrix so far: contrast-stretched between the 2nd and the 99.8th
    /// percentile of its known scores, in viridis, with the path and the truth.
    pub fn log(&mut self, rec: &RecordingStream) -> Result<()> {
        self.scratch.clear();
        self.scratch.extend(self.cells.iter().copied().filter(|v| v.is_finite()));
        if self.scratch.len() < 2 {
            return Ok(());
        }
        let n = self.scratch.len();
        let at = |s: &mut Vec<f32>, q: f64| {
            let k = ((n - 1) as f64 * q) as usize;
            *s.select_nth_unstable_by(k, f32::total_cmp).1
        };
        let lo = at(&mut self.scratch, 0.02);
        let hi = at(&mut self.scratch, 0.998);
        let span = (hi - lo).max(f32::MIN_POSITIVE);
        self.rgb.clear();
        for v in &self.cells {
            let c =
                if v.is_finite() { self.lut[((v - lo) / span * 255.0).clamp(0.0, 255.0) as usize] } else { [0, 0, 0] };
            self.rgb.extend_from_slice(&c);
        }
        super::encode_jpeg(&self.rgb, self.cols, self.rows, &mut self.jpeg)?;
        rec.log(
            "eval/similarity",
            &rerun::EncodedImage::from_file_contents(self.jpeg.clone())
                .with_media_type(rerun::MediaType::JPEG)
                .with_magnification_filter(rerun::components::MagnificationFilter::Nearest),
        )
        .map_err(rr_err)?;
        let points = |cols: &[Option<f32>]| -> Vec<[f32; 2]> {
            cols.iter().enumerate().filter_map(|(r, c)| c.map(|c| [c, r as f32 + 0.5])).collect()
        };
        let dot = (self.cols.max(self.rows) as f32 / 300.0).max(0.5);
        rec.log(
            "eval/similarity/truth",
            &rerun::Points2D::new(points(&self.truth)).with_radii([dot]).with_colors([TRUTH]).with_draw_order(2.0),
        )
        .map_err(rr_err)?;
        rec.log(
            "eval/similarity/path",
            &rerun::Points2D::new(points(&self.path)).with_radii([dot * 1.5]).with_colors([PATH]).with_draw_order(3.0),
        )
        .map_err(rr_err)?;
        let (w, h) = (self.cols as f32, self.rows as f32);
        let pad = w.max(h) * 0.07;
        rec.log(
            "eval/similarity/axes",
            &rerun::Points2D::new([[w / 2.0, -pad], [-pad, h / 2.0]])
                .with_labels([format!("references → ({})", self.references), format!("queries ↓ ({})", self.expected)])
                .with_radii([0.01])
                .with_colors([Color::from_rgb(200, 200, 200)])
                .with_show_labels(true),
        )
        .map_err(rr_err)
    }
}

/// Draws precision against recall for each `(name, curve, AUC)` in a 100 x 100 frame
/// (y up) with ticks every 0.2, axis titles and the AUCs as the title.
pub fn pr_curve(rec: &RecordingStream, curves: &[(&str, &PrCurve, f64)]) -> Result<()> {
    if curves.is_empty() {
        return Ok(());
    }
    let light = Color::from_rgb(110, 110, 110);
    let text = Color::from_rgb(210, 210, 210);
    let frame = vec![[0.0, 0.0], [100.0, 0.0], [100.0, 100.0], [0.0, 100.0], [0.0, 0.0]];
    let mut grid = vec![frame];
    let mut tick_pos = Vec::new();
    let mut tick_text = Vec::new();
    for i in 0..=5 {
        let v = i as f32 * 20.0;
        grid.push(vec![[v, 0.0], [v, 100.0]]);
        grid.push(vec![[0.0, v], [100.0, v]]);
        tick_pos.push([v, 105.0]);
        tick_text.push(format!("{:.1}", v / 100.0));
        tick_pos.push([-7.0, 100.0 - v]);
        tick_text.push(format!("{:.1}", v / 100.0));
    }
    rec.log_static(
        "eval/pr_curve/grid",
        &rerun::LineStrips2D::new(grid).with_colors([light]).with_radii([0.15]).with_draw_order(1.0),
    )
    .map_err(rr_err)?;
    rec.log_static(
        "eval/pr_curve/ticks",
        &rerun::Points2D::new(tick_pos)
            .with_labels(tick_text)
            .with_radii([0.01])
            .with_colors([text])
            .with_show_labels(true),
    )
    .map_err(rr_err)?;
    const COLOURS: [Color; 3] = [rgb(255, 90, 40), rgb(120, 170, 255), rgb(150, 150, 150)];
    let mut title = Vec::new();
    for (i, (name, c, auc)) in curves.iter().enumerate() {
        let pts: Vec<[f32; 2]> =
            c.recall.iter().zip(&c.precision).map(|(r, p)| [100.0 * *r as f32, 100.0 * (1.0 - *p as f32)]).collect();
        rec.log_static(
            format!("eval/pr_curve/{}", name.replace(' ', "_")),
            &rerun::LineStrips2D::new([pts]).with_colors([COLOURS[i % 3]]).with_radii([0.6]).with_draw_order(3.0),
        )
        .map_err(rr_err)?;
        title.push((format!("{name}: AUC-PR {auc:.3}"), COLOURS[i % 3]));
    }
    let n = title.len();
    rec.log_static(
        "eval/pr_curve/legend",
        &rerun::Points2D::new((0..n).map(|i| [50.0, 124.0 + 9.0 * i as f32]))
            .with_labels(title.iter().map(|t| t.0.clone()))
            .with_colors(title.iter().map(|t| t.1))
            .with_radii([0.01])
            .with_show_labels(true),
    )
    .map_err(rr_err)?;
    rec.log_static(
        "eval/pr_curve/axes",
        &rerun::Points2D::new([[50.0, 113.0], [-17.0, 50.0]])
            .with_labels(["recall →", "precision ↑"])
            .with_colors([text])
            .with_radii([0.01])
            .with_show_labels(true),
    )
    .map_err(rr_err)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_and_candidates_are_max_pooled_into_the_columns() {
        let mut out = Vec::new();
        pool_row(&[0.1, 0.5, 0.2, 0.3, 0.9, 0.0], 3, &mut out);
        assert_eq!(out, [0.5, 0.3, 0.9]);
        pool_row(&[0.1, 0.2], 4, &mut out);
        assert_eq!(out[0], 0.1);
        assert_eq!(out[2], 0.2);
        assert_eq!(out[1], f32::NEG_INFINITY, "a column with no reference stays unknown");
        let c = |reference, score| Candidate { reference, score };
        pool_candidates(&[c(5, 0.4), c(4, 0.6), c(0, 0.1)], 6, 3, &mut out);
        assert_eq!(out, [0.1, f32::NEG_INFINITY, 0.6]);
    }

    #[test]
    fn the_matrix_is_bounded_and_maps_queries_and_references_onto_it() {
        let m = SimMatrix::new(100_000, 2_000_000);
        assert_eq!((m.rows, m.cols), (SIM_MAX, SIM_MAX));
        assert_eq!(m.row(99_999), SIM_MAX - 1);
        assert_eq!(m.row(150_000), SIM_MAX - 1, "a longer drive than announced stays in the last row");
        assert_eq!(m.col(1_999_999), SIM_MAX as f32 - 0.5);
        let small = SimMatrix::new(50, 200);
        assert_eq!((small.rows, small.cols), (50, 200));
        assert_eq!(small.row(7), 7);
    }
}
