//! Where results go: `matches.csv` ([`csv`]), `results.mcap` ([`mcap`]), attention
//! heatmaps ([`attention`]), and here `summary.json` and the printed report.

pub mod attention;
pub mod csv;
pub mod mcap;
#[cfg(feature = "rerun")]
pub mod rerun;
pub mod review;

use std::path::Path;

use serde::Serialize;

use crate::error::{Error, Result};
use crate::eval::Metrics;

/// Per-stage times in milliseconds (medians over frames), METHOD.md 3.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Timing {
    /// M_f: CNN forward per frame.
    pub cnn: f64,
    /// M_e: region extraction per frame.
    pub regions: f64,
    /// M_v: VLAD encoding per frame.
    pub vlad: f64,
    /// t_e = M_f + M_e + M_v.
    pub encode: f64,
    /// M_m: one descriptor comparison (single-query matching time / references).
    pub match_per_reference: f64,
    /// M_q = t_e + M_m * R.
    pub retrieval: f64,
    /// Reading and decoding one image.
    pub decode: f64,
    /// Time a frame waited in the pipeline's queues.
    pub queued: f64,
}

/// `summary.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub queries: usize,
    pub references: usize,
    pub recall_at: Option<std::collections::BTreeMap<String, f64>>,
    pub auc_pr: Option<f64>,
    pub extended_precision: Option<f64>,
    pub timing_ms: Timing,
    pub frames_per_second: f64,
    pub descriptor_floats: usize,
    pub model: String,
    pub pipeline: String,
    /// Frames that could not be decoded and were skipped (`--bad-frames skip`).
    pub skipped_frames: usize,
    /// Set when the query log was damaged: results cover the frames before the damage.
    pub input_damage: Option<String>,
}

impl Summary {
    pub fn new(queries: usize, references: usize, metrics: Option<&Metrics>, timing: Timing) -> Summary {
        Summary {
            queries,
            references,
            recall_at: metrics.map(|m| m.recall_at.iter().map(|(n, r)| (n.to_string(), *r)).collect()),
            auc_pr: metrics.map(|m| m.auc_pr),
            extended_precision: metrics.map(|m| m.extended_precision),
            timing_ms: timing,
            frames_per_second: 0.0,
            descriptor_floats: 0,
            model: String::new(),
            pipeline: String::new(),
            skipped_frames: 0,
            input_damage: None,
        }
    }

    pub fn write(&self, path: &Path) -> Result<()> {
        let json = serde_json::to_string_pretty(self).map_err(|e| Error::Invalid(e.to_string()))?;
        std::fs::write(path, json + "\n").map_err(|e| Error::io(path, e))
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
                    "R@1 {:.3}   R@5 {:.3}   R@10 {:.3}   AUC-PR {:.3}   EP {:.3}\n",
                    r["1"],
                    r["5"],
                    r["10"],
                    self.auc_pr.unwrap_or(0.0),
                    self.extended_precision.unwrap_or(0.0)
                );
            }
            None => s += "no ground truth: recognition quality not evaluated\n",
        }
        let t = &self.timing_ms;
        s += &format!(
            "per frame (median ms): M_f {:.2}  M_e {:.2}  M_v {:.2}  t_e {:.2}  M_m {:.5}/reference  M_q {:.2} (R = {})\n",
            t.cnn, t.regions, t.vlad, t.encode, t.match_per_reference, t.retrieval, self.references
        );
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

/// Median of a sample (0 when empty).
pub fn median(v: &[f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len();
    if n % 2 == 1 {
        s[n / 2]
    } else {
        (s[n / 2 - 1] + s[n / 2]) / 2.0
    }
}
