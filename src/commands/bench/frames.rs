//! What the log's frames cost before the CNN: decoding them, and resizing them into the
//! CNN's input, as the pipeline does it (reduced while decoding where a frame is more
//! than twice the input) against a full-size decode and the CNN's resize of that.

use std::path::Path;

use serde::Serialize;

use super::{time_ms, Stat};
use crate::cnn::preprocess::rgb_to_tensor;
use crate::cnn::spec::InputSpec;
use crate::error::{Error, Result};
use crate::source::{self, Fit, Frame, RawFrame, Selection};

/// Per-frame costs of the first frames of the log, one thread.
#[derive(Debug, Serialize)]
pub(crate) struct FrameBench {
    /// The frames' own size, `WxH`.
    pub source: String,
    /// What the decode stage hands the CNN, `WxH`.
    pub decoded: String,
    /// Decoding as the pipeline does (reduced for the input), ms per frame.
    pub decode_ms: Stat,
    /// Decoding at full size, ms per frame.
    pub full_decode_ms: Stat,
    /// The CNN's resize (and normalisation) of what the decode stage hands it.
    pub resize_ms: Stat,
    /// The CNN's resize of the full-size frame.
    pub full_resize_ms: Stat,
}

pub(super) fn bench_frames(path: &Path, input: &InputSpec, quick: bool) -> Result<FrameBench> {
    let log = source::open(path, &Selection { every: 1, ..Default::default() })?;
    let count = if quick { 8 } else { 24 };
    let mut raws: Vec<RawFrame> = Vec::new();
    log.stream(&|_| true, &mut |raw| {
        raws.push(raw);
        raws.len() < count
    })?;
    let fit = Fit { width: input.width, height: input.height };
    let (mut full, mut fitted) = (Frame::default(), Frame::default());
    let first =
        raws.first().ok_or_else(|| Error::Input { path: path.to_path_buf(), reason: "has no frames".into() })?;
    source::decode(first, &mut full)?;
    source::decode_for(first, &mut fitted, Some(fit))?;
    let mut i = 0;
    let mut next = || {
        i += 1;
        &raws[i % raws.len()]
    };
    let reps = raws.len().max(8);
    let full_decode_ms = time_ms(|| source::decode(next(), &mut full).unwrap_or(()), 2, reps);
    let decode_ms = time_ms(|| source::decode_for(next(), &mut fitted, Some(fit)).unwrap_or(()), 2, reps);
    let mut tensor = vec![0.0f32; 3 * input.width * input.height];
    let full_resize_ms = time_ms(|| rgb_to_tensor(&full.rgb, full.width, full.height, input, &mut tensor), 2, reps);
    let resize_ms = time_ms(|| rgb_to_tensor(&fitted.rgb, fitted.width, fitted.height, input, &mut tensor), 2, reps);
    Ok(FrameBench {
        source: format!("{}x{}", full.width, full.height),
        decoded: format!("{}x{}", fitted.width, fitted.height),
        decode_ms,
        full_decode_ms,
        resize_ms,
        full_resize_ms,
    })
}
