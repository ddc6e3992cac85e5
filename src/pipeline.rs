//! The streaming pipeline: frames flow one way through bounded channels,
//!
//! ```text
//! indices -> [decode x D] -> frames -> [encode x W: CNN, regions, VLAD] -> results
//!         -> re-order to input order -> sink (database, matcher, writers)
//! ```
//!
//! Bounded channels give backpressure, so memory stays flat whatever the length of the
//! traverse; frame and descriptor buffers circulate through pools instead of being
//! allocated per frame. The first error stops the feeder, what is in flight drains,
//! and the error (of the earliest frame) is returned after the sink has received
//! every frame before it.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use crossbeam_channel::{bounded, Receiver, Sender};

use crate::encoder::{Encoder, EncoderSpec, StageTimes};
use crate::error::{Error, Result};
use crate::source::{Frame, ImageFolder};
use crate::vlad::Codebook;

/// What the encoders produce per frame.
#[derive(Debug, Clone)]
pub enum Product {
    /// The stacked regional descriptors (`rows x dim`), for codebook training.
    Rows,
    /// The VLAD descriptor.
    Descriptor(Arc<Codebook>),
}

/// One encoded frame, delivered to the sink in input order.
#[derive(Debug)]
pub struct Encoded {
    /// Position among the frames fed (0-based).
    pub seq: usize,
    pub frame_index: usize,
    pub stamp_ns: i64,
    pub name: String,
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
    pub times: StageTimes,
    /// Milliseconds the decoded frame waited for an encoder.
    pub queued_ms: f64,
}

/// Worker counts.
#[derive(Debug, Clone, Copy)]
pub struct Options {
    pub decoders: usize,
    pub workers: usize,
}

/// Totals of one pass.
#[derive(Debug, Clone, Copy, Default)]
pub struct Stats {
    pub frames: usize,
    pub wall_s: f64,
}

/// A source the pipeline can pull frames from.
pub trait FrameSource: Sync {
    /// Loads frame `i` of the source into `frame`.
    fn load(&self, i: usize, frame: &mut Frame) -> Result<()>;
}

impl FrameSource for ImageFolder {
    fn load(&self, i: usize, frame: &mut Frame) -> Result<()> {
        ImageFolder::load(self, i, frame)
    }
}

struct Decoded {
    seq: usize,
    frame: Result<Frame>,
    at: Instant,
}

/// Runs `frames` (indices into `source`) through the encoders, calling `sink` with
/// each result in order. A sink error stops the pass too.
pub fn run<S: FrameSource>(
    source: &S,
    frames: &[usize],
    spec: Arc<EncoderSpec>,
    product: Product,
    opts: Options,
    progress: &indicatif::ProgressBar,
    mut sink: impl FnMut(&Encoded) -> Result<()>,
) -> Result<Stats> {
    let start = Instant::now();
    let decoders = opts.decoders.max(1);
    let workers = opts.workers.max(1);
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let threads_each = (cores / workers).max(1);
    let stop = AtomicBool::new(false);

    let (job_tx, job_rx) = bounded::<(usize, usize)>(2 * decoders);
    let (dec_tx, dec_rx) = bounded::<Decoded>(2 * workers);
    let (out_tx, out_rx) = bounded::<(usize, Result<Encoded>)>(2 * workers);
    let (frame_pool_tx, frame_pool_rx) = bounded::<Frame>(4 * (decoders + workers));
    let (data_pool_tx, data_pool_rx) = bounded::<Vec<f32>>(8 * workers + 8);

    let mut first_error: Option<(usize, Error)> = None;
    let mut delivered = 0usize;
    std::thread::scope(|s| {
        let stop = &stop;
        s.spawn(move || {
            for (seq, &i) in frames.iter().enumerate() {
                if stop.load(Ordering::Relaxed) || job_tx.send((seq, i)).is_err() {
                    break;
                }
            }
        });
        for _ in 0..decoders {
            let (job_rx, dec_tx, pool) = (job_rx.clone(), dec_tx.clone(), frame_pool_rx.clone());
            s.spawn(move || decode_worker(source, job_rx, dec_tx, pool));
        }
        drop((job_rx, dec_tx));
        for _ in 0..workers {
            let (dec_rx, out_tx) = (dec_rx.clone(), out_tx.clone());
            let (frame_pool, data_pool) = (frame_pool_tx.clone(), data_pool_rx.clone());
            let (spec, product) = (spec.clone(), product.clone());
            s.spawn(move || {
                let mut enc = Encoder::new(spec);
                enc.set_threads(threads_each);
                for d in dec_rx {
                    let res = d.frame.map(|frame| {
                        let queued_ms = d.at.elapsed().as_secs_f64() * 1e3;
                        let mut data = data_pool.try_recv().unwrap_or_default();
                        let mut times = StageTimes::default();
                        match &product {
                            Product::Rows => {
                                enc.regions(&frame.rgb, frame.width, frame.height, &mut times);
                                data.clear();
                                data.extend_from_slice(enc.rows());
                            }
                            Product::Descriptor(cb) => {
                                data.resize(cb.descriptor_len(), 0.0);
                                enc.encode(&frame.rgb, frame.width, frame.height, cb, &mut data, &mut times);
                            }
                        }
                        times.decode = frame.decode_ms;
                        let e = Encoded {
                            seq: d.seq,
                            frame_index: frame.index,
                            stamp_ns: frame.stamp_ns,
                            name: frame.name.clone(),
                            width: frame.width,
                            height: frame.height,
                            data,
                            times,
                            queued_ms,
                        };
                        let _ = frame_pool.try_send(frame);
                        e
                    });
                    if out_tx.send((d.seq, res)).is_err() {
                        break;
                    }
                }
            });
        }
        drop((dec_rx, out_tx, frame_pool_tx));

        // The sink: re-order, deliver, recycle.
        let mut pending: BTreeMap<usize, Result<Encoded>> = BTreeMap::new();
        let mut next = 0usize;
        for (seq, res) in out_rx {
            pending.insert(seq, res);
            while let Some(res) = pending.remove(&next) {
                next += 1;
                if first_error.is_some() {
                    continue;
                }
                match res.and_then(|e| {
                    progress.inc(1);
                    sink(&e)?;
                    let _ = data_pool_tx.try_send(e.data);
                    Ok(())
                }) {
                    Ok(()) => delivered += 1,
                    Err(err) => {
                        stop.store(true, Ordering::Relaxed);
                        first_error = Some((next - 1, err));
                    }
                }
            }
            // Errors of later frames still stop the feeder at once.
            if pending.values().any(|r| r.is_err()) {
                stop.store(true, Ordering::Relaxed);
            }
        }
        // Frames after a gap that never arrives (the feeder stopped) are dropped; an
        // error among them is the one to report if none came earlier.
        if first_error.is_none() {
            if let Some((seq, Err(e))) = pending.into_iter().find(|(_, r)| r.is_err()) {
                first_error = Some((seq, e));
            }
        }
    });
    if let Some((_, e)) = first_error {
        return Err(e);
    }
    Ok(Stats { frames: delivered, wall_s: start.elapsed().as_secs_f64() })
}

fn decode_worker<S: FrameSource>(
    source: &S,
    jobs: Receiver<(usize, usize)>,
    out: Sender<Decoded>,
    pool: Receiver<Frame>,
) {
    for (seq, i) in jobs {
        let mut frame = pool.try_recv().unwrap_or_default();
        let t = Instant::now();
        let res = source.load(i, &mut frame).map(|_| {
            frame.decode_ms = t.elapsed().as_secs_f64() * 1e3;
            frame
        });
        if out.send(Decoded { seq, frame: res, at: Instant::now() }).is_err() {
            break;
        }
    }
}
