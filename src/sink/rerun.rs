//! Rerun recordings for visual review: per query frame, the image, where the network
//! looked (a heatmap and the strongest region boxes of each layer), the matched
//! reference, the scores and whether the match was right; per-stage timing; and at the
//! end the precision-recall curve, a summary table and the similarity matrix.
//!
//! Entity tree (timelines `frame` and `log_time`):
//! `query/image`, `query/attention/<layer>` (+ `/boxes`), `match/reference/image`,
//! `match/score`, `match/runner_up`, `match/correct`, `match/confidence` (sequence
//! stage), `match/reference_index`, `timing/<stage>`, `eval/pr_curve`, `eval/summary`,
//! and `eval/similarity` (the score matrix, growing with the drive, with the chosen
//! path in `/path` and the ground truth in `/truth` drawn over it).

use super::attention::{colour8 as colour, encode_jpeg, grid};
use super::{MatchView, RerunTarget as Target};
use crate::cnn::Shape;
use crate::error::{Error, Result};
use crate::regions::LayerRegions;
use crate::source::Frame;
use crate::timing::FrameTimes;

fn rr_err<E: std::error::Error + Send + Sync + 'static>(e: E) -> Error {
    Error::Rerun { what: "cannot log to the recording".into(), source: Box::new(e) }
}

/// How many of each layer's strongest regions are drawn as boxes.
const BOXES: usize = 12;
/// The similarity matrix image is at most this many pixels a side.
const SIM_MAX: usize = 512;

/// A recording being written.
pub struct RerunSink {
    rec: rerun::RecordingStream,
    /// For a saved recording: the temporary file it is written to and its destination.
    file: Option<(std::path::PathBuf, std::path::PathBuf)>,
    layer_names: Vec<String>,
    shapes: Vec<Shape>,
    jpeg: Vec<u8>,
    heat: Vec<u8>,
    grid: Vec<f32>,
    references: usize,
    /// Max-pooled similarity matrix, `sim_rows x sim_cols`.
    sim: Vec<f32>,
    sim_rows: usize,
    sim_cols: usize,
    expected_queries: usize,
    /// Per row of the matrix image: the column of the chosen match and of the truth.
    path: Vec<Option<f32>>,
    truth: Vec<Option<f32>>,
    /// Queries between two logs of the growing matrix.
    sim_every: usize,
    /// Reference thumbnails (JPEG), logged as the matched reference of each query.
    reference_images: std::sync::Arc<Vec<Vec<u8>>>,
}

impl RerunSink {
    /// Opens a recording of a run whose region layers are `layer_names` with these
    /// feature-map shapes, against `references` references, for about
    /// `expected_queries` queries (sizes the similarity matrix).
    pub fn open(
        target: &Target,
        layer_names: &[String],
        shapes: &[Shape],
        reference_images: std::sync::Arc<Vec<Vec<u8>>>,
        expected_queries: usize,
    ) -> Result<RerunSink> {
        let references = reference_images.len();
        let builder = rerun::RecordingStreamBuilder::new("camal");
        let mut file = None;
        let rec = match target {
            Target::Save(p) => {
                if let Some(dir) = p.parent().filter(|d| !d.as_os_str().is_empty()) {
                    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
                }
                let tmp = crate::files::temporary_name(p);
                file = Some((tmp.clone(), p.clone()));
                builder.save(&tmp).map_err(|e| Error::Rerun {
                    what: format!("{}: cannot write the recording", p.display()),
                    source: Box::new(e),
                })?
            }
            Target::Connect(None) => builder.connect_grpc().map_err(|e| Error::Rerun {
                what: "cannot connect to the viewer at its default address".into(),
                source: Box::new(e),
            })?,
            Target::Connect(Some(url)) => builder.connect_grpc_opts(url.clone()).map_err(|e| Error::Rerun {
                what: format!("cannot connect to the viewer at {url}"),
                source: Box::new(e),
            })?,
            Target::Spawn => builder.spawn().map_err(|e| Error::Rerun {
                what: "cannot start the viewer (is `rerun` on PATH? pip install rerun-sdk==0.36.3)".into(),
                source: Box::new(e),
            })?,
        };
        let sim_rows = expected_queries.clamp(1, SIM_MAX);
        let sim_cols = references.clamp(1, SIM_MAX);
        let sink = RerunSink {
            rec,
            file,
            layer_names: layer_names.to_vec(),
            shapes: shapes.to_vec(),
            jpeg: Vec::new(),
            heat: Vec::new(),
            grid: Vec::new(),
            references,
            sim: vec![f32::NEG_INFINITY; sim_rows * sim_cols],
            sim_rows,
            sim_cols,
            expected_queries: expected_queries.max(1),
            path: vec![None; sim_rows],
            truth: vec![None; sim_rows],
            // About 48 snapshots of the growing matrix whatever the drive's length.
            sim_every: (expected_queries / 48).max(1),
            reference_images,
        };
        sink.blueprint()?;
        Ok(sink)
    }

    /// Query, attention, matched reference and the score plot side by side; timing and
    /// evaluation below.
    fn blueprint(&self) -> Result<()> {
        use rerun::blueprint::{
            Blueprint, BlueprintActivation, Horizontal, Spatial2DView, TextDocumentView, TimeSeriesView, Vertical,
        };
        let mut attention = vec!["+ query/image".to_string()];
        attention.extend(self.layer_names.iter().map(|l| format!("+ query/attention/{l}/**")));
        let top = Horizontal::new([
            Spatial2DView::new("query").with_origin("query").with_contents(["+ query/image"]).into(),
            Spatial2DView::new("attention").with_origin("query").with_contents(attention).into(),
            Spatial2DView::new("matched reference").with_origin("match/reference").into(),
            TimeSeriesView::new("scores")
                .with_contents(["+ match/score", "+ match/runner_up", "+ match/correct", "+ match/confidence"])
                .into(),
        ]);
        let bottom = Horizontal::new([
            TimeSeriesView::new("best reference index").with_contents(["+ match/reference_index"]).into(),
            TimeSeriesView::new("timing (ms)").with_origin("timing").into(),
            Spatial2DView::new("precision-recall").with_origin("eval/pr_curve").into(),
            Spatial2DView::new("similarity").with_origin("eval/similarity").into(),
            TextDocumentView::new("summary").with_origin("eval/summary").into(),
        ]);
        Blueprint::new(Vertical::new([top.into(), bottom.into()]))
            .send(&self.rec, BlueprintActivation::default())
            .map_err(rr_err)
    }

    /// A JPEG thumbnail (at most 320 pixels wide) of a reference frame, to show it
    /// when it is matched.
    pub fn thumbnail(f: &Frame) -> Result<Vec<u8>> {
        let mut out = Vec::new();
        if f.width > 320 {
            let img = image::RgbImage::from_raw(f.width as u32, f.height as u32, f.rgb.clone())
                .ok_or(Error::Encode { what: "thumbnail", reason: "frame size does not match its pixels".into() })?;
            let h = (f.height * 320 / f.width).max(1) as u32;
            let small = image::imageops::resize(&img, 320, h, image::imageops::FilterType::Triangle);
            encode_jpeg(small.as_raw(), 320, h as usize, &mut out)?;
        } else {
            encode_jpeg(&f.rgb, f.width, f.height, &mut out)?;
        }
        Ok(out)
    }

    fn set_time(&self, seq: usize, stamp_ns: i64) {
        self.rec.set_time_sequence("frame", seq as i64);
        self.rec.set_timestamp_nanos_since_epoch("log_time", stamp_ns);
    }

    /// Logs a query frame: its image and the attention of each layer.
    pub fn log_query(&mut self, seq: usize, frame: &Frame, layers: &[LayerRegions]) -> Result<()> {
        self.set_time(seq, frame.stamp_ns);
        encode_jpeg(&frame.rgb, frame.width, frame.height, &mut self.jpeg)?;
        self.rec
            .log(
                "query/image",
                &rerun::EncodedImage::from_file_contents(self.jpeg.clone()).with_media_type(rerun::MediaType::JPEG),
            )
            .map_err(rr_err)?;
        for ((name, l), s) in self.layer_names.iter().zip(layers).zip(&self.shapes) {
            // The heat map at feature-grid resolution, coloured, alpha = heat; a scale
            // transform lays it over the image, and the boxes (children) follow it.
            let max = grid(l, *s, &mut self.grid).max(f32::MIN_POSITIVE);
            self.heat.clear();
            for v in &self.grid {
                let t = v / max;
                let [r, g, b] = colour(t);
                self.heat.extend_from_slice(&[r, g, b, (t * 190.0) as u8]);
            }
            let path = format!("query/attention/{name}");
            let (sx, sy) = (frame.width as f32 / s.w as f32, frame.height as f32 / s.h as f32);
            self.rec.log(path.as_str(), &rerun::Transform3D::from_scale([sx, sy, 1.0])).map_err(rr_err)?;
            self.rec
                .log(
                    path.as_str(),
                    &rerun::Image::from_rgba32(self.heat.clone(), [s.w as u32, s.h as u32]).with_draw_order(1.0),
                )
                .map_err(rr_err)?;
            let top = &l.regions[..l.regions.len().min(BOXES)];
            let emax = top.first().map(|r| r.energy).unwrap_or(1.0).max(f32::MIN_POSITIVE);
            let boxes = rerun::Boxes2D::from_mins_and_sizes(
                top.iter().map(|r| (r.bbox[1] as f32, r.bbox[0] as f32)),
                top.iter().map(|r| ((r.bbox[3] - r.bbox[1]) as f32, (r.bbox[2] - r.bbox[0]) as f32)),
            )
            .with_colors(top.iter().map(|r| {
                let [a, b, c] = colour(r.energy / emax);
                rerun::Color::from_rgb(a, b, c)
            }))
            .with_labels(top.iter().map(|r| format!("c{} {:.2}", r.channel, r.energy)))
            .with_draw_order(2.0);
            self.rec.log(format!("{path}/boxes").as_str(), &boxes).map_err(rr_err)?;
        }
        Ok(())
    }

    /// Remembers a query's scores for the similarity matrix (max-pooled).
    pub fn add_scores(&mut self, seq: usize, scores: &[f32]) {
        let row = self.sim_row(seq);
        for (r, &s) in scores.iter().enumerate() {
            let col = r * self.sim_cols / self.references.max(1);
            let cell = &mut self.sim[row * self.sim_cols + col.min(self.sim_cols - 1)];
            *cell = cell.max(s);
        }
    }

    /// Logs a query's answer: the best reference's image, the scores, correctness, the
    /// best reference index, and the sequence confidence.
    pub fn log_match(&mut self, m: &MatchView) -> Result<()> {
        let MatchView { seq, stamp_ns, best, score, runner_up, correct, confidence, truth } = *m;
        self.set_time(seq, stamp_ns);
        if let Some(img) = self.reference_images.get(best) {
            self.rec
                .log(
                    "match/reference/image",
                    &rerun::EncodedImage::from_file_contents(img.clone()).with_media_type(rerun::MediaType::JPEG),
                )
                .map_err(rr_err)?;
        }
        self.rec.log("match/score", &rerun::Scalars::single(score as f64)).map_err(rr_err)?;
        self.rec.log("match/runner_up", &rerun::Scalars::single(runner_up as f64)).map_err(rr_err)?;
        self.rec.log("match/reference_index", &rerun::Scalars::single(best as f64)).map_err(rr_err)?;
        if let Some(c) = correct {
            self.rec.log("match/correct", &rerun::Scalars::single(if c { 1.0 } else { 0.0 })).map_err(rr_err)?;
        }
        if let Some(c) = confidence {
            self.rec.log("match/confidence", &rerun::Scalars::single(c as f64)).map_err(rr_err)?;
        }
        let row = self.sim_row(seq);
        let col = |r: usize| (r * self.sim_cols / self.references.max(1)) as f32 + 0.5;
        self.path[row] = Some(col(best));
        self.truth[row] = truth.map(col);
        if (seq + 1) % self.sim_every == 0 {
            self.log_similarity()?;
        }
        Ok(())
    }

    fn sim_row(&self, seq: usize) -> usize {
        (seq * self.sim_rows / self.expected_queries).min(self.sim_rows - 1)
    }

    /// Logs the similarity matrix so far (contrast stretched between the 2nd and the
    /// 99.8th percentile of its scores) with the chosen path and the ground truth.
    fn log_similarity(&self) -> Result<()> {
        let mut finite: Vec<f32> = self.sim.iter().copied().filter(|v| v.is_finite()).collect();
        if finite.len() < 2 {
            return Ok(());
        }
        finite.sort_by(f32::total_cmp);
        let at = |q: f64| finite[((finite.len() - 1) as f64 * q) as usize];
        let (lo, hi) = (at(0.02), at(0.998));
        let span = (hi - lo).max(f32::MIN_POSITIVE);
        let grey: Vec<u8> = self
            .sim
            .iter()
            .map(|v| if v.is_finite() { ((v - lo) / span * 255.0).clamp(0.0, 255.0) as u8 } else { 0 })
            .collect();
        self.rec
            .log("eval/similarity", &rerun::Image::from_l8(grey, [self.sim_cols as u32, self.sim_rows as u32]))
            .map_err(rr_err)?;
        let points = |cols: &[Option<f32>]| -> Vec<[f32; 2]> {
            cols.iter().enumerate().filter_map(|(r, c)| c.map(|c| [c, r as f32 + 0.5])).collect()
        };
        self.rec
            .log(
                "eval/similarity/truth",
                &rerun::Points2D::new(points(&self.truth))
                    .with_radii([1.5])
                    .with_colors([rerun::Color::from_rgb(60, 220, 90)])
                    .with_draw_order(2.0),
            )
            .map_err(rr_err)?;
        self.rec
            .log(
                "eval/similarity/path",
                &rerun::Points2D::new(points(&self.path))
                    .with_radii([1.0])
                    .with_colors([rerun::Color::from_rgb(255, 60, 40)])
                    .with_draw_order(3.0),
            )
            .map_err(rr_err)?;
        Ok(())
    }

    /// Logs a frame's stage times.
    pub fn log_timing(&self, seq: usize, stamp_ns: i64, t: &FrameTimes) -> Result<()> {
        self.set_time(seq, stamp_ns);
        for (k, v) in t.stages() {
            self.rec.log(format!("timing/{k}").as_str(), &rerun::Scalars::single(v)).map_err(rr_err)?;
        }
        Ok(())
    }

    /// Logs the end-of-run views (static): the PR curve, the summary table and the
    /// similarity matrix; then flushes the recording.
    pub fn finish(self, curve: Option<&crate::eval::PrCurve>, summary_markdown: &str) -> Result<()> {
        if let Some(c) = curve {
            // x = recall, y = precision, in a 0..100 frame; image y points down.
            let pts: Vec<[f32; 2]> = c
                .recall
                .iter()
                .zip(&c.precision)
                .map(|(r, p)| [100.0 * *r as f32, 100.0 * (1.0 - *p as f32)])
                .collect();
            let axes = vec![vec![[0.0, 0.0], [0.0, 100.0], [100.0, 100.0]]];
            self.rec
                .log_static(
                    "eval/pr_curve/axes",
                    &rerun::LineStrips2D::new(axes).with_colors([rerun::Color::from_rgb(128, 128, 128)]),
                )
                .map_err(rr_err)?;
            self.rec
                .log_static(
                    "eval/pr_curve",
                    &rerun::LineStrips2D::new([pts])
                        .with_labels(["precision (up) vs recall (right)"])
                        .with_colors([rerun::Color::from_rgb(255, 80, 40)]),
                )
                .map_err(rr_err)?;
        }
        self.rec.log_static("eval/summary", &rerun::TextDocument::from_markdown(summary_markdown)).map_err(rr_err)?;
        // The whole drive, at the last frame's time.
        self.log_similarity()?;
        self.rec.flush_blocking().map_err(rr_err)?;
        let RerunSink { rec, file, .. } = self;
        drop(rec);
        if let Some((tmp, path)) = file {
            crate::files::commit_path(&tmp, &path)?;
        }
        Ok(())
    }
}
