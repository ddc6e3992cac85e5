//! `matches.csv`: one row per query, streamed as results come. `reference_index`,
//! `score` and the `top_*` lists are the final answer (with the sequence stage on: its
//! match, confidence and candidates); `image_*` the single-image match. With positions,
//! `error_m` is the answer's distance from the query and `query_x` ... `reference_y`
//! where both were taken, in local metres (empty where unknown).

use std::io::Write;
use std::path::{Path, PathBuf};

use super::{Answer, Located, References};
use crate::error::{Error, Result};
use crate::files::AtomicFile;

/// The header line.
pub const HEADER: &str = "query_index,query_stamp_ns,reference_index,reference_stamp_ns,score,top_references,top_scores,image_reference_index,image_score,error_m,query_x,query_y,reference_x,reference_y";

/// The `matches.csv` writer.
pub struct MatchesCsv {
    path: PathBuf,
    w: AtomicFile,
}

impl MatchesCsv {
    /// Creates the file and writes the header.
    pub fn create(path: &Path) -> Result<MatchesCsv> {
        let mut w = AtomicFile::create(path)?;
        writeln!(w, "{HEADER}").map_err(|e| Error::io(path, e))?;
        Ok(MatchesCsv { path: path.to_path_buf(), w })
    }

    /// Writes one query's row.
    pub fn write(&mut self, r: &Answer, references: &References<'_>, at: &Located) -> Result<()> {
        let (best, image) = (r.best(), r.image_best());
        let refs: Vec<String> = r.top().iter().map(|c| c.reference.to_string()).collect();
        let scores: Vec<String> = r.top().iter().map(|c| format!("{:.6}", c.score)).collect();
        let metres = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v:.3}"));
        writeln!(
            self.w,
            "{},{},{},{},{:.6},{},{},{},{:.6},{},{},{},{},{}",
            r.query_index,
            r.query_stamp_ns,
            best.reference,
            references.stamp(best.reference),
            best.score,
            refs.join(";"),
            scores.join(";"),
            image.reference,
            image.score,
            metres(at.error_m()),
            metres(at.query.map(|p| p.x)),
            metres(at.query.map(|p| p.y)),
            metres(at.answer.map(|p| p.x)),
            metres(at.answer.map(|p| p.y)),
        )
        .map_err(|e| Error::io(&self.path, e))
    }

    /// Completes the file (renamed into place).
    pub fn finish(self) -> Result<()> {
        self.w.commit()
    }
}
