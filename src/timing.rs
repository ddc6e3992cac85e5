//! Per-stage times: one measurement type ([`FrameTimes`], what one frame cost in each
//! stage), a collection of them over a pass ([`Times`]), and the medians a run reports
//! ([`Timing`], METHOD.md 3). The printed report, `summary.json`, the `/camal/timing`
//! MCAP messages, the Rerun plots and `camal bench` all derive from these.

use serde::Serialize;

/// Milliseconds each stage spent on one frame, and the time it waited in queues.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct FrameTimes {
    /// Reading and decoding the image.
    pub decode: f64,
    /// M_f: the CNN forward pass (resize included).
    pub cnn: f64,
    /// M_e: region extraction.
    pub regions: f64,
    /// M_v: VLAD encoding.
    pub vlad: f64,
    /// Matching against the database (the frame's share of its block's GEMM).
    #[serde(rename = "match")]
    pub matching: f64,
    /// The sequence stage.
    pub sequence: f64,
    /// Time spent in channels between stages (waiting for a free worker).
    pub queued: f64,
}

impl FrameTimes {
    /// The stages by name, in pipeline order (`queued` last: it is waiting, not work).
    pub fn stages(&self) -> [(&'static str, f64); 7] {
        [
            ("decode", self.decode),
            ("cnn", self.cnn),
            ("regions", self.regions),
            ("vlad", self.vlad),
            ("match", self.matching),
            ("sequence", self.sequence),
            ("queued", self.queued),
        ]
    }

    /// t_e = M_f + M_e + M_v.
    pub fn encode(&self) -> f64 {
        self.cnn + self.regions + self.vlad
    }
}

/// The frame times of one pass, in frame order.
#[derive(Debug, Clone, Default)]
pub struct Times {
    pub frames: Vec<FrameTimes>,
    /// Wall-clock seconds of the whole pass.
    pub wall_s: f64,
}

impl Times {
    pub fn push(&mut self, t: &FrameTimes) {
        self.frames.push(*t);
    }

    /// The median over frames of one field.
    pub fn median(&self, field: impl Fn(&FrameTimes) -> f64) -> f64 {
        median(&self.frames.iter().map(field).collect::<Vec<_>>())
    }

    /// Frames per second of the pass (0 when it did not run).
    pub fn frames_per_second(&self) -> f64 {
        if self.wall_s > 0.0 {
            self.frames.len() as f64 / self.wall_s
        } else {
            0.0
        }
    }

    /// The medians a run reports, with M_m (one query against one reference, measured
    /// apart on the single-query path) and R references for M_q.
    pub fn summary(&self, match_per_reference: f64, references: usize) -> Timing {
        let (cnn, regions, vlad) = (self.median(|t| t.cnn), self.median(|t| t.regions), self.median(|t| t.vlad));
        let encode = cnn + regions + vlad;
        Timing {
            cnn,
            regions,
            vlad,
            encode,
            match_per_reference,
            retrieval: encode + match_per_reference * references as f64,
            sequence: self.median(|t| t.sequence),
            decode: self.median(|t| t.decode),
            queued: self.median(|t| t.queued),
        }
    }
}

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
    /// M_s: the sequence stage per query (0 when it is off).
    pub sequence: f64,
    /// Reading and decoding one image.
    pub decode: f64,
    /// Time a frame waited in the pipeline's queues.
    pub queued: f64,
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

/// Milliseconds since `t`.
pub fn ms_since(t: std::time::Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}
