//! `summary.json` and the report printed at the end of a run: counts, recognition
//! quality (of the final answer and, with the sequence stage on, of single images) and
//! the stage times.

use std::collections::BTreeMap;
use std::path::Path;

use serde::Serialize;

use crate::error::{Error, Result};
use crate::eval::Metrics;
use crate::positions::{Coverage, ErrorStats};
use crate::timing::Timing;

/// Recognition quality of one kind of answer.
#[derive(Debug, Clone, Serialize)]
pub struct Quality {
    pub recall_at: BTreeMap<String, f64>,
    pub auc_pr: f64,
    pub extended_precision: f64,
    /// With positions: the answers' errors in metres.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error_m: Option<ErrorStats>,
    /// With positions: R@1 within each distance (metres) of the query.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub recall_at_m: Option<BTreeMap<String, f64>>,
}

/// What a run knew of positions.
#[derive(Debug, Clone, Serialize)]
pub struct PositionReport {
    pub reference: Coverage,
    pub query: Coverage,
    /// "geodetic" (east-north-up metres about the origin) or the poses' frame.
    pub frame: String,
    /// The local frame's origin, latitude, longitude (degrees) and altitude (metres),
    /// for geodetic positions.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub origin: Option<[f64; 3]>,
    /// The ground truth's radius, when it comes from positions.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub radius_m: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_yaw_deg: Option<f64>,
    /// Queries with a position but no reference within the radius (off the map).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub off_map: Option<usize>,
}

impl Quality {
    pub fn of(m: &Metrics) -> Quality {
        Quality {
            recall_at: m.recall_at.iter().map(|(n, r)| (n.to_string(), *r)).collect(),
            auc_pr: m.auc_pr,
            extended_precision: m.extended_precision,
            error_m: None,
            recall_at_m: None,
        }
    }

    fn line(&self) -> String {
        let r = &self.recall_at;
        let at = |k: &str| r.get(k).copied().unwrap_or(0.0);
        format!(
            "R@1 {:.3}   R@5 {:.3}   R@10 {:.3}   AUC-PR {:.3}   EP {:.3}",
            at("1"),
            at("5"),
            at("10"),
            self.auc_pr,
            self.extended_precision
        )
    }
}

/// One line of errors in metres: the median, p90 and max, and R@1 within each distance.
fn metres_line(e: Option<&ErrorStats>, r: Option<&BTreeMap<String, f64>>) -> Option<String> {
    let e = e?;
    let mut line = format!("error median {:.2} m   p90 {:.2} m   max {:.2} m", e.median, e.p90, e.max);
    if let Some(r) = r {
        let mut at: Vec<(f64, f64)> = r.iter().filter_map(|(k, v)| Some((k.parse::<f64>().ok()?, *v))).collect();
        at.sort_by(|a, b| a.0.total_cmp(&b.0));
        let within: Vec<String> = at.iter().map(|(d, v)| format!("{d} m {v:.3}")).collect();
        line += &format!("   R@1 within {}", within.join(", "));
    }
    Some(line)
}

/// `summary.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub queries: usize,
    pub references: usize,
    pub recall_at: Option<std::collections::BTreeMap<String, f64>>,
    pub auc_pr: Option<f64>,
    pub extended_precision: Option<f64>,
    /// With the sequence stage on: the single-image answers' quality (the keys above
    /// are then the sequence answers').
    #[serde(skip_serializing_if = "Option::is_none")]
    pub single_image: Option<Quality>,
    /// With the sequence stage on: its settings.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sequence: Option<serde_json::Value>,
    pub timing_ms: Timing,
    pub frames_per_second: f64,
    pub descriptor_floats: usize,
    pub model: String,
    pub pipeline: String,
    /// Frames that could not be decoded and were skipped (`--bad-frames skip`).
    pub skipped_frames: usize,
    /// Set when the query log was damaged: results cover the frames before the damage.
    pub input_damage: Option<String>,
    /// Set when the run failed or stopped early: why.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// With positions: where they came from and how many frames have one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub positions: Option<PositionReport>,
    /// With positions: the final answers' errors in metres (median, p90, p99, max over
    /// the answers whose query and reference both have a position).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error_m: Option<ErrorStats>,
    /// With positions: R@1 within 2, 5, 10, 25 m (and the ground truth's radius), over
    /// the queries with a position.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub recall_at_m: Option<BTreeMap<String, f64>>,
    /// The files of the output directory this run wrote. One it failed to write is not
    /// listed, and an earlier run's copy of it is removed: the directory never mixes
    /// two runs' outputs.
    pub outputs: Vec<String>,
}

impl Summary {
    pub fn new(queries: usize, references: usize, metrics: Option<&Metrics>, timing: Timing) -> Summary {
        Summary {
            queries,
            references,
            recall_at: metrics.map(|m| m.recall_at.iter().map(|(n, r)| (n.to_string(), *r)).collect()),
            auc_pr: metrics.map(|m| m.auc_pr),
            extended_precision: metrics.map(|m| m.extended_precision),
            single_image: None,
            sequence: None,
            timing_ms: timing,
            frames_per_second: 0.0,
            descriptor_floats: 0,
            model: String::new(),
            pipeline: String::new(),
            skipped_frames: 0,
            input_damage: None,
            error: None,
            positions: None,
            error_m: None,
            recall_at_m: None,
            outputs: Vec::new(),
        }
    }

    pub fn write(&self, path: &Path) -> Result<()> {
        let json =
            serde_json::to_string_pretty(self).map_err(|e| Error::Encode { what: "summary", reason: e.to_string() })?;
        crate::files::write_atomic(path, (json + "\n").as_bytes())
    }

    /// The summary as a Markdown table, for the Rerun recording.
    pub fn markdown(&self) -> String {
        let t = &self.timing_ms;
        let mut s = String::from("# camal run\n\n| | |\n|---|---|\n");
        s += &format!("| queries | {} |\n| references | {} |\n", self.queries, self.references);
        if let Some(r) = &self.recall_at {
            for k in ["1", "5", "10"] {
                s += &format!("| R@{k} | {:.3} |\n", r[k]);
            }
            s += &format!(
                "| AUC-PR | {:.3} |\n| EP | {:.3} |\n",
                self.auc_pr.unwrap_or(0.0),
                self.extended_precision.unwrap_or(0.0)
            );
        }
        if let Some(q) = &self.single_image {
            let at = |k: &str| q.recall_at.get(k).copied().unwrap_or(0.0);
            s +=
                &format!("| single images: R@1 / R@5 / AUC-PR | {:.3} / {:.3} / {:.3} |\n", at("1"), at("5"), q.auc_pr);
        }
        for (k, v) in [
            ("M_f (CNN)", t.cnn),
            ("M_e (regions)", t.regions),
            ("M_v (VLAD)", t.vlad),
            ("t_e (encode)", t.encode),
            ("M_q (retrieval)", t.retrieval),
        ] {
            s += &format!("| {k} | {v:.2} ms |\n");
        }
        s += &format!(
            "| M_m (per reference) | {:.5} ms |\n| throughput | {:.1} frames/s |\n",
            t.match_per_reference, self.frames_per_second
        );
        s += &format!("\nmodel: {}\n\npipeline: {}\n", self.model, self.pipeline);
        s
    }

    /// The human report printed at the end of a run.
    pub fn report(&self) -> String {
        let mut s = String::new();
        s += &format!("queries {}   references {}\n", self.queries, self.references);
        match &self.recall_at {
            Some(r) => {
                s += &format!(
                    "{}R@1 {:.3}   R@5 {:.3}   R@10 {:.3}   AUC-PR {:.3}   EP {:.3}\n",
                    if self.single_image.is_some() { "sequence:      " } else { "" },
                    r["1"],
                    r["5"],
                    r["10"],
                    self.auc_pr.unwrap_or(0.0),
                    self.extended_precision.unwrap_or(0.0)
                );
            }
            None => s += "no ground truth: recognition quality not evaluated\n",
        }
        if let Some(q) = &self.single_image {
            s += &format!("single images: {}\n", q.line());
        }
        if let Some(p) = &self.positions {
            s += &format!(
                "positions: {} of {} queries, {} of {} references ({})\n",
                p.query.with_position, p.query.frames, p.reference.with_position, p.reference.frames, p.frame
            );
        }
        if let Some(line) = metres_line(self.error_m.as_ref(), self.recall_at_m.as_ref()) {
            s += &format!("{}{line}\n", if self.single_image.is_some() { "sequence:      " } else { "" });
        }
        if let Some(line) =
            self.single_image.as_ref().and_then(|q| metres_line(q.error_m.as_ref(), q.recall_at_m.as_ref()))
        {
            s += &format!("single images: {line}\n");
        }
        let t = &self.timing_ms;
        s += &format!(
            "per frame (median ms): M_f {:.2}  M_e {:.2}  M_v {:.2}  t_e {:.2}  M_m {:.5}/reference  M_q {:.2} (R = {})\n",
            t.cnn, t.regions, t.vlad, t.encode, t.match_per_reference, t.retrieval, self.references
        );
        if self.sequence.is_some() {
            s += &format!("sequence stage M_s {:.3} ms/query\n", t.sequence);
        }
        s += &format!(
            "throughput {:.1} frames/s (decode {:.2} ms/frame, queued {:.2} ms/frame)\n",
            self.frames_per_second, t.decode, t.queued
        );
        if self.skipped_frames > 0 {
            s += &format!("skipped {} undecodable frames\n", self.skipped_frames);
        }
        if let Some(d) = &self.input_damage {
            s += &format!("input damaged: {d}\n");
        }
        s
    }
}
