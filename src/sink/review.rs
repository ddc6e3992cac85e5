//! The Rerun review sinks of a run, or nothing when none is asked for (or camal was
//! built without the `rerun` feature, in which case asking only warns).

#[cfg(feature = "rerun")]
use std::sync::Arc;

use super::{MatchView, RerunTarget};
use crate::cnn::Shape;
use crate::error::Result;
use crate::pipeline::Item;
#[cfg(feature = "rerun")]
use crate::source;
use crate::source::FrameSource;
use crate::timing::FrameTimes;

/// Zero or more open recordings.
#[derive(Default)]
pub struct Review {
    #[cfg(feature = "rerun")]
    sinks: Vec<super::rerun::RerunSink>,
}

impl Review {
    /// Opens a recording per target; reads the reference traverse once for the
    /// thumbnails shown as matched references.
    pub fn open(
        targets: &[RerunTarget],
        reference: &dyn FrameSource,
        layer_names: &[String],
        shapes: &[Shape],
        expected_queries: usize,
    ) -> Result<Review> {
        if targets.is_empty() {
            return Ok(Review::default());
        }
        #[cfg(feature = "rerun")]
        {
            let mut thumbs = Vec::new();
            let mut err = None;
            reference.stream(&|_| true, &mut |raw| {
                let mut f = source::Frame::default();
                match source::decode(&raw, &mut f).and_then(|_| super::rerun::RerunSink::thumbnail(&f)) {
                    Ok(t) => thumbs.push(t),
                    Err(e) => {
                        // Keep indices aligned with the database; the frame has no picture.
                        err.get_or_insert(e);
                        thumbs.push(Vec::new());
                    }
                }
                true
            })?;
            if let Some(e) = err {
                eprintln!("warning: some reference thumbnails for the recording could not be made: {e}");
            }
            let thumbs = Arc::new(thumbs);
            let sinks = targets
                .iter()
                .map(|t| super::rerun::RerunSink::open(t, layer_names, shapes, thumbs.clone(), expected_queries))
                .collect::<Result<Vec<_>>>()?;
            Ok(Review { sinks })
        }
        #[cfg(not(feature = "rerun"))]
        {
            // A pipeline file that asks for a recording still runs on such a build.
            let _ = (reference, layer_names, shapes, expected_queries);
            eprintln!(
                "warning: no Rerun recording: this camal was built without the `rerun` feature (rebuild with default features)"
            );
            Ok(Review::default())
        }
    }

    /// Whether anything is recorded.
    pub fn is_active(&self) -> bool {
        #[cfg(feature = "rerun")]
        return !self.sinks.is_empty();
        #[cfg(not(feature = "rerun"))]
        false
    }

    /// A query frame as it leaves the pipeline.
    pub fn query(&mut self, item: &Item) -> Result<()> {
        #[cfg(feature = "rerun")]
        for s in &mut self.sinks {
            s.log_query(item.seq, &item.frame, &item.layers)?;
        }
        let _ = item;
        Ok(())
    }

    /// A query's scores against every reference, as they are computed (the
    /// similarity matrix).
    pub fn scores(&mut self, seq: usize, row: &[f32]) {
        #[cfg(feature = "rerun")]
        for s in &mut self.sinks {
            s.add_scores(seq, row);
        }
        let _ = (seq, row);
    }

    /// A query's final answer and its stage times.
    pub fn matched(&mut self, m: &MatchView, times: &FrameTimes) -> Result<()> {
        #[cfg(feature = "rerun")]
        for s in &mut self.sinks {
            s.log_match(m)?;
            s.log_timing(m.seq, m.stamp_ns, times)?;
        }
        let _ = (m, times);
        Ok(())
    }

    /// The end-of-run views; flushes.
    pub fn finish(self, curve: Option<&crate::eval::PrCurve>, summary_markdown: &str) -> Result<()> {
        #[cfg(feature = "rerun")]
        for s in self.sinks {
            s.finish(curve, summary_markdown)?;
        }
        let _ = (curve, summary_markdown);
        Ok(())
    }
}
