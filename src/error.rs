//! The library's error type: each variant carries the facts a user needs to fix the
//! problem (which file, what was expected, what was found).

use std::path::PathBuf;

/// Everything that can go wrong inside the camal library.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: cannot decode image: {reason}")]
    Image { path: PathBuf, reason: String },
    #[error("{path}: no images (.png, .jpg, .jpeg) in this folder")]
    EmptyFolder { path: PathBuf },
    #[error("{path}: not a valid model file: {reason}")]
    Model { path: PathBuf, reason: String },
    #[error("model has no layer named {name:?}; layers are: {known}")]
    UnknownLayer { name: String, known: String },
    #[error("{path}: not a valid codebook: {reason}")]
    Codebook { path: PathBuf, reason: String },
    #[error("{path}: not a valid projection: {reason}")]
    Projection { path: PathBuf, reason: String },
    #[error("{path}: not a valid reference database: {reason}")]
    Database { path: PathBuf, reason: String },
    #[error("{path}: {reason}")]
    Config { path: PathBuf, reason: String },
    #[error("{path}: positions: {reason}")]
    Positions { path: PathBuf, reason: String },
    #[error("{path}: bad ground truth: {reason}")]
    GroundTruth { path: PathBuf, reason: String },
    #[error("{path}: {topic} message at log time {log_time}: {reason}")]
    Message { path: PathBuf, topic: String, log_time: u64, reason: String },
    #[error("{path}: not a readable MCAP log: {reason}")]
    Log { path: PathBuf, reason: String },
    /// The log is damaged (truncated, bad CRC) after some frames; results for the frames
    /// before the damage were computed and written.
    #[error(
        "{path}: log damaged after {frames} frames: {reason} (results for the frames before the damage were kept)"
    )]
    Damaged { path: PathBuf, frames: usize, reason: String },
    /// Parts of the query log were skipped as damaged; every other frame was answered,
    /// each at its own place in the log.
    #[error("{path}: {reason}; the results for the {frames} other frames were written, each at its place in the log")]
    DamageSkipped { path: PathBuf, frames: usize, reason: String },
    /// The reference traverse is damaged: no map is made of part of a route.
    #[error(
        "{path}: damaged after {frames} frames: {reason}; nothing was written (a map must not miss part of the route)"
    )]
    DamagedReference { path: PathBuf, frames: usize, reason: String },
    #[error("interrupted after {frames} frames; the results for them were written")]
    Interrupted { frames: usize },
    #[error("interrupted while {doing}; nothing was written")]
    InterruptedBefore { doing: &'static str },
    #[error("{path}: {reason}")]
    Input { path: PathBuf, reason: String },
    #[error("{path}: {reason}")]
    Output { path: PathBuf, reason: String },
    #[error("{path}: cannot write MCAP: {}", mcap_reason(source))]
    WriteMcap {
        path: PathBuf,
        #[source]
        source: mcap::McapError,
    },
    #[error("rerun: {what}: {source}")]
    Rerun {
        what: String,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    #[error("cannot encode {what}: {reason}")]
    Encode { what: &'static str, reason: String },
    #[error("{0}")]
    Usage(String),
    /// A file the run needs is not there.
    #[error("{path}: {what}")]
    Missing { path: PathBuf, what: String },
    #[error("layer {layer:?}: {reason}")]
    Layer { layer: String, reason: String },
    #[error("{0}")]
    Layers(String),
    /// Training a codebook or a projection failed.
    #[error("cannot train {what}: {reason}")]
    Training { what: &'static str, reason: String },
}

/// The library's result alias.
pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    /// Wraps an I/O error with the path it happened on.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), source }
    }

    pub(crate) fn training_codebook(reason: String) -> Self {
        Error::Training { what: "a codebook", reason }
    }

    pub(crate) fn training_projection(reason: String) -> Self {
        Error::Training { what: "a projection", reason }
    }
}

/// An MCAP writer's error, with the system's reason where it has one (its I/O error
/// says only "I/O error from writing").
fn mcap_reason(e: &mcap::McapError) -> String {
    match e {
        mcap::McapError::Io(io) => io.to_string(),
        e => e.to_string(),
    }
}
