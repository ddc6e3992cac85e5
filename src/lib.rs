//! camal: CAMAL visual place recognition on robot drive logs.
//!
//! A frame flows one way through the stages, each a module:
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
//! [`matcher`], followed
//! along the route by the [`sequence`] stage, and written by [`sink::Outputs`];
//! [`eval`] scores it, [`timing`] measures it. [`config`] resolves pipeline files;
//! [`commands`] are the CLI's jobs, wiring these parts together.
//!
//! Modules lower in that stack never import ones above them.

pub mod cli;
pub mod cnn;
pub mod commands;
pub mod config;
pub mod cpu;
pub mod database;
pub mod encoder;
pub mod error;
pub mod eval;
pub mod files;
pub mod gemm;
pub mod index;
pub mod matcher;
pub mod pipeline;
pub mod projection;
pub mod regions;
pub mod sequence;
pub mod simd;
pub mod sink;
pub mod source;
pub mod tensorfile;
pub mod timing;
pub mod variants;
pub mod vlad;

pub use error::{Error, Result};
