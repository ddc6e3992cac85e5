//! camal: CAMAL visual place recognition on robot drive logs.
//!
//! A robot drives a route once (the reference traverse) and again later (the query
//! traverse); for every query frame camal finds the reference frame taken at the same
//! place. A frame flows one way through the stages, each a module:
//!
//! ```text
//! source (image folders, MCAP logs) -> decode -> cnn -> regions -> vlad
//!     -> projection -> matcher -> sequence -> sink (matches.csv, results.mcap, Rerun, summary.json)
//! ```
//!
//! Where things happen: a frame is read and decoded in [`source`], encoded by the
//! [`encoder`] (CNN, regions, VLAD; [`pipeline`] runs those stages concurrently over
//! bounded channels), optionally made compact by the [`projection`], matched against
//! the [`database`] (memory-mapped; through its IVF-PQ [`index`] for large maps) by the
//! [`matcher`], followed along the route by the [`sequence`] stage, and written by
//! [`sink::Outputs`]; [`eval`] scores it, [`timing`] measures it. Every query's
//! [`Answer`] goes down that chain as one type.
//!
//! Above the stages sits the application layer that the CLI and the Python bindings
//! share: a [`Job`] is a pipeline file ([`config`]) with its [`Overrides`] applied, its
//! model loaded and its codebook and projection trained or read; [`map`] writes and
//! opens the map's files (database, index, shards); [`matching`] runs a query traverse
//! against a map to every output. Modules lower in that stack never import ones above
//! them.
//!
//! # Example
//!
//! Encode the sample drive's frames with the embedded model, and find for night frames
//! the day frames taken at the same place (what `camal run` does, without the
//! pipeline's threads, the sequence stage and the outputs):
//!
//! ```
//! use std::sync::Arc;
//! use camal::timing::FrameTimes;
//! use camal::{Database, Encoder, EncoderNetwork, Frame, FrameSource, GroundTruth, KMeans, LayerSetting, Model, Selection};
//!
//! // Every `step`-th frame of a traverse, decoded.
//! fn frames(path: &str, step: usize) -> camal::Result<Vec<Frame>> {
//!     let source = camal::source::open(path.as_ref(), &Selection::default())?;
//!     let (mut frames, mut failed) = (Vec::new(), None);
//!     source.stream(&|i| i % step == 0, &mut |raw| {
//!         let mut f = Frame::default();
//!         let decoded = camal::source::decode(&raw, &mut f);
//!         frames.push(f);
//!         decoded.map_err(|e| failed = Some(e)).is_ok()
//!     })?;
//!     failed.map_or(Ok(frames), Err)
//! }
//! let (day, night) = (frames("sample_logs/reference", 1)?, frames("sample_logs/query", 20)?);
//!
//! let model = Model::embedded()?;
//! let layers = [LayerSetting { name: "b10.dw".into(), scale: 30.0 }];
//! let network = Arc::new(EncoderNetwork::new(&model, &layers, 100, None)?);
//! let mut encoder = Encoder::new(network.clone());
//! let mut times = FrameTimes::default();
//!
//! // A small codebook from the regional features of some day frames.
//! let mut rows = Vec::new();
//! for f in day.iter().step_by(10) {
//!     encoder.regions(&f.rgb, f.width, f.height, &mut times);
//!     rows.extend_from_slice(encoder.rows());
//! }
//! let (codebook, _) = KMeans { words: 16, ..KMeans::default() }.train(&rows, network.dim, "example".into())?;
//!
//! // The map: one VLAD descriptor per day frame.
//! let mut map = Database::new(codebook.descriptor_len(), "example".into(), String::new());
//! let mut descriptor = vec![0.0; codebook.descriptor_len()];
//! for f in &day {
//!     encoder.encode(&f.rgb, f.width, f.height, &codebook, &mut descriptor, &mut times);
//!     map.push(&descriptor, f.index as i64, f.stamp_ns, &f.name);
//! }
//!
//! // Each night frame against every day frame; the best score is the answer.
//! let truth = GroundTruth::from_csv("sample_logs/ground_truth.csv".as_ref())?;
//! let mut scores = Vec::new();
//! let mut right = 0;
//! for q in &night {
//!     encoder.encode(&q.rgb, q.width, q.height, &codebook, &mut descriptor, &mut times);
//!     camal::matcher::score_one(&map, &descriptor, &mut scores);
//!     let best = (0..scores.len()).max_by(|&a, &b| scores[a].total_cmp(&scores[b])).unwrap();
//!     right += usize::from(truth.is_correct(q.index, map.frame_index(best)));
//! }
//! assert!(2 * right > night.len(), "{right} of {} night frames placed right", night.len());
//! # Ok::<(), camal::Error>(())
//! ```

// The library's API: the stages and the application layer.
pub mod answer;
pub mod cnn;
pub mod config;
pub mod database;
pub mod encoder;
pub mod error;
pub mod eval;
pub mod index;
pub mod job;
pub mod map;
pub mod matcher;
pub mod matching;
pub mod overrides;
pub mod pipeline;
pub mod positions;
pub mod projection;
pub mod regions;
pub mod sequence;
pub mod sink;
pub mod source;
pub mod timing;
pub mod vlad;

// Public only for the `camal` binary (its command line and commands) and for the
// tests, benchmarks and examples that reach kernels and test-data tools: not API.
#[doc(hidden)]
pub mod cli;
#[doc(hidden)]
pub mod commands;
#[doc(hidden)]
pub mod cpu;
#[doc(hidden)]
pub mod files;
#[doc(hidden)]
pub mod gemm;
#[doc(hidden)]
pub mod variants;

mod simd;
mod tensorfile;

pub use answer::{Answer, SequenceAnswer};
pub use cnn::Model;
pub use config::PipelineSettings;
pub use database::{Database, Storage};
pub use encoder::{Encoder, EncoderNetwork, LayerSetting};
pub use error::{Error, Result};
pub use eval::{GroundTruth, Metrics};
pub use files::names as output_names;
pub use index::{Index, IndexParams, SearchParams};
pub use job::Job;
pub use map::Map;
pub use matcher::{BlockMatcher, Candidate, Search};
pub use matching::Feed;
pub use overrides::Overrides;
pub use projection::Projection;
pub use sequence::{SequenceMatcher, SequenceParams, SequenceStage};
pub use sink::{Outcome, Outputs, Summary};
pub use source::{Frame, FrameSource, ImageFolder, McapLog, Selection};
pub use vlad::{Codebook, KMeans};
