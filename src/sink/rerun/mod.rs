//! The Rerun recording of a run, laid out for review: per query frame the query with
//! where the network looked, the matched reference framed green or red, the correct
//! reference and the top candidates; plots of scores, correctness, reference indices
//! and stage times; the similarity matrix growing with the drive; a text log of every
//! failure; at the end the precision-recall curve and a summary with the worst
//! stretches. Runs on the review thread ([`super::review`]), never on the pipeline's.
//!
//! Entity tree: `query/image`, `query/frame` (its label), `query/attention/<layer>/heat`
//! and `/boxes`; `match/reference/{image,frame}`, `match/truth/{image,frame}`,
//! `match/candidates/<k>` (+ `/frames`); scalars `match/score`, `match/runner_up`,
//! `match/margin`, `match/wrong`, `match/correct`, `match/confidence`,
//! `match/reference_index`, `match/truth_index`, `match/image_reference_index`;
//! `timing/<stage>`; `eval/failures` (text log); `eval/similarity` (+ `/path`, `/truth`,
//! `/cursor`, `/axes`); `eval/pr_curve/**`; `eval/summary`; with positions `eval/error_m`
//! and the map ([`map`]): `geo/{route,query,track,answers,errors}` (geodetic) or
//! `map/...` (local metres).
//!
//! Timelines: `frame` (the query's position in the stream) and the log's own clock,
//! `log_time` (or `header_stamp` with `--stamp header`; none for image folders, which
//! have no clock). Rerun's own processing clock is turned off: it would collide.

mod blueprint;
mod map;
mod plots;

use std::sync::Arc;

use rerun::{Color, RecordingStream};

pub use plots::{pool_candidates, pool_row, SimMatrix};

use super::attention::encode_jpeg;
use super::{MatchView, RerunTarget as Target, STRIP};
use crate::cnn::Shape;
use crate::error::{Error, Result};
use crate::eval::PrCurve;
use crate::source::Frame;

fn rr_err<E: std::error::Error + Send + Sync + 'static>(e: E) -> Error {
    Error::Rerun { what: "cannot log to the recording".into(), source: Box::new(e) }
}

/// How many of each layer's strongest regions are drawn as boxes (the strongest one is
/// labelled with its layer and channel: more labels hide the image).
pub const BOXES: usize = 8;
/// Gap between two thumbnails of the strip, in pixels.
const STRIP_GAP: f32 = 8.0;

/// An opaque colour, usable in constants.
const fn rgb(r: u8, g: u8, b: u8) -> Color {
    Color(rerun::datatypes::Rgba32(((r as u32) << 24) | ((g as u32) << 16) | ((b as u32) << 8) | 0xff))
}

const GREEN: Color = rgb(40, 200, 80);
const RED: Color = rgb(235, 50, 40);
const GREY: Color = rgb(170, 170, 170);

/// The colour of a region layer: one hue per layer, so that both layers can be told
/// apart over the same image.
pub fn layer_colour(layer: usize) -> [u8; 3] {
    const HUES: [[u8; 3]; 4] = [[255, 150, 20], [20, 200, 255], [220, 90, 255], [120, 255, 90]];
    HUES[layer % HUES.len()]
}

/// One reference frame's picture, as a JPEG.
#[derive(Debug, Clone)]
pub struct Thumb {
    jpeg: rerun::datatypes::Blob,
    width: u32,
    height: u32,
}

impl Thumb {
    /// A JPEG of `f` at most `max_width` pixels wide.
    pub fn of(f: &Frame, max_width: usize) -> Result<Thumb> {
        let mut out = Vec::new();
        let (w, h) = if f.width > max_width {
            let img = image::RgbImage::from_raw(f.width as u32, f.height as u32, f.rgb.clone())
                .ok_or(Error::Encode { what: "thumbnail", reason: "frame size does not match its pixels".into() })?;
            let h = (f.height * max_width / f.width).max(1);
            let small =
                image::imageops::resize(&img, max_width as u32, h as u32, image::imageops::FilterType::Triangle);
            encode_jpeg(small.as_raw(), max_width, h, &mut out)?;
            (max_width, h)
        } else {
            encode_jpeg(&f.rgb, f.width, f.height, &mut out)?;
            (f.width, f.height)
        };
        Ok(Thumb { jpeg: out.into(), width: w as u32, height: h as u32 })
    }

    fn image(&self) -> rerun::EncodedImage {
        rerun::EncodedImage::new(self.jpeg.clone()).with_media_type(rerun::MediaType::JPEG)
    }
}

/// The reference traverse as the review shows it: a thumbnail (at most 320 pixels
/// wide) for the matched and the correct reference, a smaller one (at most 96) for
/// the candidate strip, and each frame's stamp. A frame that could not be decoded has
/// no picture, so indices stay those of the traverse.
#[derive(Debug, Default)]
pub struct References {
    pub large: Vec<Option<Thumb>>,
    pub small: Vec<Option<Thumb>>,
    pub stamps_ns: Vec<i64>,
}

impl References {
    /// Adds the next frame of the traverse (None: it could not be read).
    pub fn push(&mut self, f: Option<&Frame>) -> Result<()> {
        let (large, small) = match f {
            Some(f) => (Some(Thumb::of(f, 320)?), Some(Thumb::of(f, 96)?)),
            None => (None, None),
        };
        self.large.push(large);
        self.small.push(small);
        self.stamps_ns.push(f.map_or(i64::MIN, |f| f.stamp_ns));
        Ok(())
    }

    pub fn len(&self) -> usize {
        self.stamps_ns.len()
    }

    pub fn is_empty(&self) -> bool {
        self.stamps_ns.is_empty()
    }

    /// Seconds from the first frame of the traverse.
    fn seconds(&self, i: usize) -> Option<f64> {
        let first = self.stamps_ns.iter().copied().find(|&s| s != i64::MIN)?;
        self.stamps_ns.get(i).filter(|&&s| s != i64::MIN).map(|&s| (s - first) as f64 * 1e-9)
    }
}

/// The attention of one region layer on a query, as the review draws it.
#[derive(Debug, Clone, Default)]
pub struct AttentionView {
    /// The layer's summed region energy on its feature grid, scaled to 0..1.
    pub heat: Vec<f32>,
    /// The strongest regions, best first: `(x0, y0, x1, y1)` in image pixels, channel.
    pub boxes: Vec<([f32; 4], u32)>,
}

/// A query frame as the review draws it.
#[derive(Debug, Clone, Default)]
pub struct QueryView {
    pub seq: usize,
    pub index: usize,
    pub stamp_ns: i64,
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
    pub layers: Vec<AttentionView>,
}

/// What a recording is made for.
pub struct Setup {
    pub layer_names: Vec<String>,
    pub shapes: Vec<Shape>,
    pub references: Arc<References>,
    /// About how many queries the drive has (sizes the similarity matrix).
    pub expected_queries: usize,
    /// The name of the log's clock timeline (None: the source has no clock).
    pub clock: Option<&'static str>,
    /// Whether correctness is known (ground truth given).
    pub has_truth: bool,
    /// With positions: the reference route (empty: no map).
    pub route: Vec<super::MapPoint>,
    /// Whether the recording streams to a viewer (it follows the newest frame).
    pub live: bool,
}

/// One query's outcome, kept for the failure summary.
#[derive(Debug, Clone, Copy)]
struct Outcome {
    seq: usize,
    stamp_ns: i64,
    correct: Option<bool>,
}

/// A recording being written.
pub struct RerunSink {
    rec: RecordingStream,
    /// For a saved recording: the temporary file it is written to and its destination.
    file: Option<(std::path::PathBuf, std::path::PathBuf)>,
    setup: Setup,
    jpeg: Vec<u8>,
    heat: Vec<u8>,
    sim: SimMatrix,
    /// Queries between two snapshots of the growing matrix.
    sim_every: usize,
    /// The first query's stamp (times are shown from it).
    first_stamp: Option<i64>,
    /// What each image view shows now: a picture is logged again only when it changes.
    shown_reference: Option<usize>,
    shown_truth: Option<usize>,
    shown_strip: [Option<usize>; STRIP],
    outcomes: Vec<Outcome>,
    /// Frames whose pictures were left out to keep up with the pipeline.
    thinned: usize,
    /// With positions: the map.
    map: Option<map::MapLog>,
}

impl RerunSink {
    /// Opens a recording and sends the review layout.
    pub fn open(target: &Target, setup: Setup) -> Result<RerunSink> {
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
        // Rerun stamps every row with the wall clock as `log_time` unless told not to:
        // that is the processing clock, and it would shadow the log's own `log_time`.
        rec.set_log_time_enabled(false);
        let sim = SimMatrix::new(setup.expected_queries, setup.references.len());
        let sink = RerunSink {
            rec,
            file,
            // About 24 snapshots of the growing matrix whatever the drive's length.
            sim_every: (setup.expected_queries / 24).max(1),
            setup,
            jpeg: Vec::new(),
            heat: Vec::new(),
            sim,
            first_stamp: None,
            shown_reference: None,
            shown_truth: None,
            shown_strip: [None; STRIP],
            outcomes: Vec::new(),
            thinned: 0,
            map: None,
        };
        let mut sink = sink;
        blueprint::send(&sink.rec, &sink.setup)?;
        sink.styles()?;
        sink.map = map::MapLog::open(&sink.rec, &sink.setup.route)?;
        Ok(sink)
    }

    /// How each plotted series looks (static: logged once).
    fn styles(&self) -> Result<()> {
        use rerun::components::MarkerShape;
        use rerun::{SeriesLines, SeriesPoints};
        let line =
            |name: &str, c: Color, w: f32| SeriesLines::new().with_names([name]).with_colors([c]).with_widths([w]);
        let points = |name: &str, c: Color, m: MarkerShape, size: f32| {
            SeriesPoints::new().with_names([name]).with_colors([c]).with_markers([m]).with_marker_sizes([size])
        };
        let rec = &self.rec;
        let blue = Color::from_rgb(70, 150, 255);
        // `match/correct` is coloured per frame (green or red), so only its name and
        // marker are static.
        rec.log_static(
            "match/correct",
            &SeriesPoints::new()
                .with_names(["correct (1) / wrong (0)"])
                .with_markers([MarkerShape::Circle])
                .with_marker_sizes([2.5]),
        )
        .map_err(rr_err)?;
        let styles: [(&str, &dyn rerun::AsComponents); 8] = [
            ("match/score", &line("best score", blue, 1.5)),
            ("match/runner_up", &line("runner-up score", Color::from_rgb(255, 170, 40), 1.0)),
            ("match/margin", &line("margin (best - runner-up)", Color::from_rgb(190, 120, 255), 1.0)),
            ("match/wrong", &points("wrong match", RED, MarkerShape::Cross, 4.0)),
            ("match/confidence", &line("sequence confidence", blue, 1.5)),
            ("match/reference_index", &points("matched reference", blue, MarkerShape::Circle, 2.0)),
            ("match/truth_index", &line("correct reference", GREEN, 2.0)),
            ("match/image_reference_index", &points("single-image best", GREY, MarkerShape::Circle, 1.0)),
        ];
        for (path, style) in styles {
            rec.log_static(path, style).map_err(rr_err)?;
        }
        let stage_colours = [
            ("decode", Color::from_rgb(150, 150, 150)),
            ("cnn", Color::from_rgb(255, 100, 60)),
            ("regions", Color::from_rgb(255, 200, 40)),
            ("vlad", Color::from_rgb(80, 200, 120)),
            ("match", Color::from_rgb(70, 150, 255)),
            ("sequence", Color::from_rgb(200, 110, 255)),
            ("queued", Color::from_rgb(170, 170, 170)),
        ];
        for (stage, c) in stage_colours {
            rec.log_static(format!("timing/{stage}"), &line(stage, c, 1.0)).map_err(rr_err)?;
        }
        Ok(())
    }

    fn set_time(&self, seq: usize, stamp_ns: i64) {
        self.rec.set_time_sequence("frame", seq as i64);
        if let Some(clock) = self.setup.clock {
            self.rec.set_timestamp_nanos_since_epoch(clock, stamp_ns);
        }
    }

    /// Seconds of a query from the first one (None without a clock).
    fn query_seconds(&mut self, stamp_ns: i64) -> Option<f64> {
        self.setup.clock?;
        let first = *self.first_stamp.get_or_insert(stamp_ns);
        Some((stamp_ns - first) as f64 * 1e-9)
    }

    /// Logs a query frame: its image, its label, and the attention of each layer.
    pub fn log_query(&mut self, q: &QueryView) -> Result<()> {
        self.set_time(q.seq, q.stamp_ns);
        encode_jpeg(&q.rgb, q.width, q.height, &mut self.jpeg)?;
        let rec = &self.rec;
        rec.log(
            "query/image",
            &rerun::EncodedImage::from_file_contents(self.jpeg.clone()).with_media_type(rerun::MediaType::JPEG),
        )
        .map_err(rr_err)?;
        let label = match self.query_seconds(q.stamp_ns) {
            Some(t) => format!("query {} · {t:.1} s", q.index),
            None => format!("query {}", q.index),
        };
        self.rec.log("query/frame", &frame_box(q.width as f32, q.height as f32, GREY)).map_err(rr_err)?;
        self.rec.log("query/caption", &caption(q.width as f32 / 2.0, q.height as f32, label, GREY)).map_err(rr_err)?;
        for (l, ((name, s), view)) in self.setup.layer_names.iter().zip(&self.setup.shapes).zip(&q.layers).enumerate() {
            let [r, g, b] = layer_colour(l);
            self.heat.clear();
            for t in &view.heat {
                // Translucent, so the scene stays readable under the strongest regions.
                // (quadratic: the few strongest regions show, the rest of the scene
                // stays clear).
                self.heat.extend_from_slice(&[r, g, b, (t * t * 110.0) as u8]);
            }
            let path = format!("query/attention/{name}");
            // The heat map stays at feature-grid resolution; a scale transform on the
            // heat entity alone lays it over the image (the boxes are in pixels: Rerun
            // 0.36 draws labels of a transformed entity where the transform is not).
            let (sx, sy) = (q.width as f32 / s.w as f32, q.height as f32 / s.h as f32);
            let heat = format!("{path}/heat");
            self.rec.log(heat.as_str(), &rerun::Transform3D::from_scale([sx, sy, 1.0])).map_err(rr_err)?;
            self.rec
                .log(
                    heat.as_str(),
                    &rerun::Image::from_rgba32(self.heat.clone(), [s.w as u32, s.h as u32])
                        .with_draw_order(1.0 + l as f32),
                )
                .map_err(rr_err)?;
            let colour = Color::from_rgb(r, g, b);
            let boxes = rerun::Boxes2D::from_mins_and_sizes(
                view.boxes.iter().map(|(b, _)| (b[0], b[1])),
                view.boxes.iter().map(|(b, _)| (b[2] - b[0], b[3] - b[1])),
            )
            .with_colors([colour])
            .with_radii([0.6])
            .with_labels(view.boxes.iter().take(1).map(|(_, c)| format!("{name} c{c}")))
            .with_show_labels(true)
            .with_draw_order(10.0 + l as f32);
            self.rec.log(format!("{path}/boxes").as_str(), &boxes).map_err(rr_err)?;
        }
        Ok(())
    }

    /// A query's scores against the references, pooled to the matrix's columns.
    pub fn add_scores(&mut self, seq: usize, pooled: &[f32]) {
        self.sim.add(seq, pooled);
    }

    /// Logs a query's answer. Without `pictures` only the facts are logged (scores,
    /// indices, timing, failures): the review thread is behind and catches up.
    pub fn log_match(&mut self, m: &MatchView, pictures: bool) -> Result<()> {
        self.set_time(m.seq, m.stamp_ns);
        let t_query = self.query_seconds(m.stamp_ns);
        if pictures {
            self.log_match_pictures(m)?;
        } else {
            self.thinned += 1;
        }
        let rec = &self.rec;
        let scalar = |path: &str, v: f64| rec.log(path, &rerun::Scalars::single(v)).map_err(rr_err);
        scalar("match/score", m.score as f64)?;
        if m.runner_up.is_finite() {
            scalar("match/runner_up", m.runner_up as f64)?;
            scalar("match/margin", (m.score - m.runner_up) as f64)?;
        }
        scalar("match/reference_index", m.best as f64)?;
        if let Some(t) = m.truth {
            scalar("match/truth_index", t as f64)?;
        }
        if let Some(i) = m.image_best {
            scalar("match/image_reference_index", i as f64)?;
        }
        if let Some(c) = m.correct {
            rec.log(
                "match/correct",
                &[
                    &rerun::Scalars::single(if c { 1.0 } else { 0.0 }) as &dyn rerun::AsComponents,
                    &rerun::SeriesPoints::update_fields().with_colors([if c { GREEN } else { RED }]),
                ],
            )
            .map_err(rr_err)?;
            if !c {
                scalar("match/wrong", m.score as f64)?;
            }
        }
        if let Some(c) = m.confidence {
            scalar("match/confidence", c as f64)?;
        }
        if let Some(e) = m.error_m {
            scalar("eval/error_m", e)?;
        }
        if let Some(map) = &mut self.map {
            map.answer(rec, m.query_at, m.answer_at, m.correct)?;
            if (m.seq + 1) % self.sim_every == 0 {
                map.log(rec)?;
            }
        }
        for (k, v) in m.times.stages() {
            scalar(&format!("timing/{k}"), v)?;
        }
        self.log_failure(m, t_query)?;
        self.outcomes.push(Outcome { seq: m.seq, stamp_ns: m.stamp_ns, correct: m.correct });
        self.sim.answer(m.seq, m.best, m.truth);
        self.sim.log_cursor(&self.rec, m.seq)?;
        if (m.seq + 1) % self.sim_every == 0 {
            self.sim.log(&self.rec)?;
        }
        Ok(())
    }

    /// The matched reference (framed green or red), the correct one and the strip.
    fn log_match_pictures(&mut self, m: &MatchView) -> Result<()> {
        let refs = self.setup.references.clone();
        let verdict = match m.correct {
            Some(true) => ("right", GREEN),
            Some(false) => ("WRONG", RED),
            None => ("", GREY),
        };
        let clock = self.setup.clock.is_some();
        let time = |i: usize| match refs.seconds(i).filter(|_| clock) {
            Some(t) => format!(" · {t:.1} s"),
            None => String::new(),
        };
        if let Some(Some(t)) = refs.large.get(m.best) {
            if self.shown_reference != Some(m.best) {
                self.rec.log("match/reference/image", &t.image()).map_err(rr_err)?;
                self.shown_reference = Some(m.best);
            }
            let score = match m.confidence {
                Some(c) => format!("confidence {c:.2}"),
                None => format!("score {:.3}", m.score),
            };
            let label = format!("{} ref {}{} · {score}", verdict.0, m.best, time(m.best));
            let (w, h) = (t.width as f32, t.height as f32);
            self.rec.log("match/reference/frame", &frame_box(w, h, verdict.1)).map_err(rr_err)?;
            let caption = caption(w / 2.0, h, label.trim_start().to_string(), verdict.1);
            self.rec.log("match/reference/caption", &caption).map_err(rr_err)?;
        }
        if let Some(truth) = m.truth {
            if let Some(Some(t)) = refs.large.get(truth) {
                if self.shown_truth != Some(truth) {
                    self.rec.log("match/truth/image", &t.image()).map_err(rr_err)?;
                    self.shown_truth = Some(truth);
                }
                let off = if m.correct == Some(false) {
                    format!(" · off by {}", m.best.abs_diff(truth))
                } else {
                    String::new()
                };
                let label = format!("correct ref {truth}{}{off}", time(truth));
                let (w, h) = (t.width as f32, t.height as f32);
                self.rec.log("match/truth/frame", &frame_box(w, h, GREEN)).map_err(rr_err)?;
                self.rec.log("match/truth/caption", &caption(w / 2.0, h, label, GREEN)).map_err(rr_err)?;
            }
        }
        // The strip: slot k holds the k-th candidate, translated into place.
        let stride = refs.small.iter().flatten().map(|t| t.width).max().unwrap_or(96) as f32 + STRIP_GAP;
        let (mut mins, mut sizes, mut labels, mut colours) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut label_at = Vec::new();
        for k in 0..STRIP {
            let slot = format!("match/candidates/{k}");
            let Some(&(c, correct)) = m.top.get(k) else {
                if self.shown_strip[k].is_some() {
                    self.rec.log(slot.as_str(), &rerun::Clear::flat()).map_err(rr_err)?;
                    self.shown_strip[k] = None;
                }
                continue;
            };
            let Some(Some(t)) = refs.small.get(c.reference) else { continue };
            if self.shown_strip[k] != Some(c.reference) {
                if self.shown_strip[k].is_none() {
                    self.rec
                        .log_static(slot.as_str(), &rerun::Transform3D::from_translation([k as f32 * stride, 0.0, 0.0]))
                        .map_err(rr_err)?;
                }
                self.rec.log(slot.as_str(), &t.image()).map_err(rr_err)?;
                self.shown_strip[k] = Some(c.reference);
            }
            mins.push((k as f32 * stride, 0.0));
            label_at.push([k as f32 * stride + t.width as f32 / 2.0, -0.15 * t.height as f32]);
            sizes.push((t.width as f32, t.height as f32));
            labels.push(if m.confidence.is_some() {
                format!("#{} ref {} · p {:.2}", k + 1, c.reference, c.score)
            } else {
                format!("#{} ref {} · {:.3}", k + 1, c.reference, c.score)
            });
            colours.push(match correct {
                Some(true) => GREEN,
                Some(false) => RED,
                None => GREY,
            });
        }
        let frames = rerun::Boxes2D::from_mins_and_sizes(mins, sizes)
            .with_colors(colours)
            .with_radii([1.5])
            .with_draw_order(10.0);
        self.rec.log("match/candidates/frames", &frames).map_err(rr_err)?;
        // Grey text: red on a red frame does not read at this size.
        let captions = rerun::Points2D::new(label_at)
            .with_labels(labels)
            .with_colors([Color::from_rgb(220, 220, 220)])
            .with_radii([0.01])
            .with_show_labels(true);
        self.rec.log("match/candidates/captions", &captions).map_err(rr_err)?;
        Ok(())
    }

    /// A wrong match, or a confident-looking one the sequence stage doubts, as a text
    /// log entry at its frame: the viewer lists them, and a click jumps there.
    fn log_failure(&self, m: &MatchView, t_query: Option<f64>) -> Result<()> {
        let at = t_query.map(|t| format!(" ({t:.1} s)")).unwrap_or_default();
        let low = m.confidence.is_some_and(|c| c < 0.5);
        let text = match (m.correct, m.truth) {
            (Some(false), truth) => {
                let metres = m.error_m.map(|e| format!(", {e:.1} m away")).unwrap_or_default();
                let right = truth
                    .map(|t| format!("; correct ref {t}, off by {}{metres}", m.best.abs_diff(t)))
                    .unwrap_or(metres.replacen(", ", "; ", 1));
                let score = match m.confidence {
                    Some(c) => format!("confidence {c:.2}"),
                    None => format!("score {:.3}", m.score),
                };
                format!("query {}{at}: matched ref {} ({score}){right}", m.query_index, m.best)
            }
            _ if low => format!(
                "query {}{at}: low confidence {:.2} in ref {}{}",
                m.query_index,
                m.confidence.unwrap_or(0.0),
                m.best,
                if m.correct == Some(true) { " (right)" } else { "" }
            ),
            _ => return Ok(()),
        };
        let level = if m.correct == Some(false) { rerun::TextLogLevel::WARN } else { rerun::TextLogLevel::INFO };
        self.rec.log("eval/failures", &rerun::TextLog::new(text).with_level(level)).map_err(rr_err)
    }

    /// Logs the end-of-run views (static): the precision-recall curves, the summary
    /// (with the worst stretches) and the whole similarity matrix; flushes and, for a
    /// saved recording, moves the file into place.
    pub fn finish(self, curves: &[(&str, &PrCurve, f64)], summary_markdown: &str) -> Result<()> {
        let tmp = self.file.as_ref().map(|(tmp, _)| tmp.clone());
        let done = self.close(curves, summary_markdown);
        if let (Err(_), Some(tmp)) = (&done, tmp) {
            // A recording that could not be finished is no output.
            let _ = std::fs::remove_file(tmp);
        }
        done
    }

    fn close(mut self, curves: &[(&str, &PrCurve, f64)], summary_markdown: &str) -> Result<()> {
        plots::pr_curve(&self.rec, curves)?;
        let mut md = summary_markdown.to_string();
        md += &worst_stretches(&self.outcomes, self.setup.clock.is_some());
        let thinned = self.thinned;
        if thinned > 0 {
            md += &format!(
                "\n\n**{thinned} of {} frames were recorded without their pictures**, to keep up with the pipeline (a live recording gets pictures for at most {} frames a second). Scores, matches, failures and timing are complete.\n",
                self.outcomes.len(),
                super::LIVE_FPS
            );
        }
        self.rec.log_static("eval/summary", &rerun::TextDocument::from_markdown(md)).map_err(rr_err)?;
        if let Some(last) = self.outcomes.last().copied() {
            self.set_time(last.seq, last.stamp_ns);
        }
        self.sim.log(&self.rec)?;
        if let Some(map) = &self.map {
            map.log(&self.rec)?;
        }
        self.rec.flush_blocking().map_err(rr_err)?;
        let RerunSink { rec, file, .. } = self;
        drop(rec);
        if let Some((tmp, path)) = file {
            crate::files::commit_path(&tmp, &path)?;
        }
        Ok(())
    }

    /// How many frames had their pictures left out so far.
    pub fn thinned(&self) -> usize {
        self.thinned
    }
}

/// A box around a whole image: the verdict's colour around a matched reference.
fn frame_box(w: f32, h: f32, colour: Color) -> rerun::Boxes2D {
    rerun::Boxes2D::from_mins_and_sizes([(0.0, 0.0)], [(w, h)])
        .with_colors([colour])
        .with_radii([(w.max(h) / 100.0).max(1.0)])
        .with_draw_order(20.0)
}

/// An image's caption, centred above it (an image `h` high): a label of an invisible
/// point, which also widens the view's bounds to show it (a box's label at the image's
/// top edge would be cut off).
fn caption(x: f32, h: f32, text: String, colour: Color) -> rerun::Points2D {
    rerun::Points2D::new([[x, -0.08 * h]])
        .with_labels([text])
        .with_colors([colour])
        .with_radii([0.01])
        .with_show_labels(true)
}

/// The longest runs of consecutive wrong matches, as a markdown section (times from the
/// first query when the source has a clock).
fn worst_stretches(outcomes: &[Outcome], clock: bool) -> String {
    let mut runs: Vec<(usize, usize)> = Vec::new();
    let mut start = None;
    for (i, o) in outcomes.iter().enumerate() {
        match (o.correct, start) {
            (Some(false), None) => start = Some(i),
            (Some(false), Some(_)) => {}
            (_, Some(s)) => {
                runs.push((s, i));
                start = None;
            }
            _ => {}
        }
    }
    if let Some(s) = start {
        runs.push((s, outcomes.len()));
    }
    if runs.is_empty() {
        return if outcomes.iter().any(|o| o.correct.is_some()) {
            "\n\nNo wrong matches.\n".into()
        } else {
            String::new()
        };
    }
    runs.sort_by_key(|&(a, b)| (std::cmp::Reverse(b - a), a));
    let mut s = String::from("\n\n## Worst stretches\n\nRuns of consecutive wrong matches, longest first (the text log `eval/failures` lists every one).\n\n| frames | length |");
    s += if clock { " time |\n|---|---|---|\n" } else { "\n|---|---|\n" };
    let first = outcomes.first().map_or(0, |o| o.stamp_ns);
    for &(a, b) in runs.iter().take(5) {
        let (oa, ob) = (outcomes[a], outcomes[b - 1]);
        s += &format!("| {}–{} | {} |", oa.seq, ob.seq, b - a);
        if clock {
            let t = |o: Outcome| (o.stamp_ns - first) as f64 * 1e-9;
            s += &format!(" {:.1}–{:.1} s |", t(oa), t(ob));
        }
        s += "\n";
    }
    let wrong: usize = runs.iter().map(|(a, b)| b - a).sum();
    s += &format!("\n{wrong} wrong in {} runs.\n", runs.len());
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn outcomes(correct: &[Option<bool>]) -> Vec<Outcome> {
        correct
            .iter()
            .enumerate()
            .map(|(i, &c)| Outcome { seq: i, stamp_ns: 1_000 + i as i64 * 100_000_000, correct: c })
            .collect()
    }

    #[test]
    fn worst_stretches_are_the_longest_runs_of_wrong_matches_first() {
        let (t, f) = (Some(true), Some(false));
        let md = worst_stretches(&outcomes(&[t, f, f, t, f, f, f, t, f]), true);
        let rows: Vec<&str> = md.lines().filter(|l| l.starts_with("| ") && !l.starts_with("| frames")).collect();
        assert_eq!(rows, ["| 4–6 | 3 | 0.4–0.6 s |", "| 1–2 | 2 | 0.1–0.2 s |", "| 8–8 | 1 | 0.8–0.8 s |"], "{md}");
        assert!(md.contains("6 wrong in 3 runs"), "{md}");
        assert!(worst_stretches(&outcomes(&[t, t]), false).contains("No wrong matches"));
        assert_eq!(worst_stretches(&outcomes(&[None, None]), false), "", "no ground truth: nothing to say");
    }
}
