//! `matches.csv`: one row per query, streamed as results come.

use std::io::Write;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::matcher::Candidate;

/// One query's result.
#[derive(Debug, Clone)]
pub struct QueryResult {
    pub query_index: usize,
    pub query_stamp_ns: i64,
    /// Best first.
    pub top: Vec<Candidate>,
}

/// The `matches.csv` writer.
pub struct MatchesCsv {
    path: PathBuf,
    w: std::io::BufWriter<std::fs::File>,
}

impl MatchesCsv {
    /// Creates the file and writes the header.
    pub fn create(path: &Path) -> Result<MatchesCsv> {
        let f = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
        let mut w = std::io::BufWriter::new(f);
        writeln!(w, "query_index,query_stamp_ns,reference_index,reference_stamp_ns,score,top_references,top_scores")
            .map_err(|e| Error::io(path, e))?;
        Ok(MatchesCsv { path: path.to_path_buf(), w })
    }

    /// Writes one query's row.
    pub fn write(&mut self, r: &QueryResult, reference_stamps: &[i64]) -> Result<()> {
        let best = r.top[0];
        let refs: Vec<String> = r.top.iter().map(|c| c.reference.to_string()).collect();
        let scores: Vec<String> = r.top.iter().map(|c| format!("{:.6}", c.score)).collect();
        writeln!(
            self.w,
            "{},{},{},{},{:.6},{},{}",
            r.query_index,
            r.query_stamp_ns,
            best.reference,
            reference_stamps[best.reference],
            best.score,
            refs.join(";"),
            scores.join(";")
        )
        .map_err(|e| Error::io(&self.path, e))
    }

    /// Flushes the file.
    pub fn finish(mut self) -> Result<()> {
        self.w.flush().map_err(|e| Error::io(&self.path, e))
    }
}
