//! `summary.json` and the report printed at the end of a run: counts, recognition
//! quality (of the final answer and, with the sequence stage on, of single images) and
//! the stage times.

use std::collections::BTreeMap;
use std::path::Path;

use serde::Serialize;

use crate::error::{Error, Result};
use crate::eval::Metrics;
use crate::timing::Timing;

/// Recognition quality of one kind of answer.
#[derive(Debug, Clone, Serialize)]
pub struct Quality {
    pub recall_at: BTreeMap<String, f64>,
    pub auc_pr: f64,
    pub extended_precision: f64,
}

impl Quality {
    pub fn of(m: &Metrics) -> Quality {
        Quality {
            recall_at: m.recall_at.iter().map(|(n, r)| (n.to_string(), *r)).collect(),
            auc_pr: m.auc_pr,
            extended_precision: m.extended_precision,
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
