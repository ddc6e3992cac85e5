//! camal: CAMAL visual place recognition on robot drive logs.
//!
//! A frame flows one way through the stages, each a module:
//!
//! ```text
//! source (image folders) -> decode -> cnn -> regions -> vlad -> matcher -> eval / outputs
//! ```
//!
//! [`pipeline`] runs decode and the encoder stages concurrently over bounded channels;
//! [`encoder`] is one worker's CNN + regions + VLAD; [`database`] stores a reference
//! traverse; [`commands`] are the CLI's jobs, built from these parts.

pub mod cli;
pub mod cnn;
pub mod commands;
pub mod config;
pub mod database;
pub mod encoder;
pub mod error;
pub mod eval;
pub mod gemm;
pub mod matcher;
pub mod pipeline;
pub mod regions;
pub mod simd;
pub mod sink;
pub mod source;
pub mod tensorfile;
pub mod vlad;

pub use error::{Error, Result};
