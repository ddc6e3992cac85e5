//! The streaming pipeline. Frames flow one way through stages joined by bounded
//! channels, each stage with its own number of workers:
//!
//! ```text
//! source -> decode xD -> cnn xC -> regions xR -> vlad xV -> re-order -> sink
//! ```
//!
//! One [`Item`] per frame carries everything the stages fill in (pixels, activations,
//! regions, descriptor, times); items are recycled through a pool, so in steady state
//! no stage allocates. Bounded channels give backpressure: memory stays flat whatever
//! the length of the log. The first error (or Ctrl-C) stops the source; what is in
//! flight drains; the sink receives every frame before the failing one, and the error
//! comes back after them.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use crossbeam_channel::{bounded, Receiver, Sender};

use crate::cnn::Workspace;
use crate::encoder::EncoderSpec;
use crate::error::{Error, Result};
use crate::regions::{LayerRegions, RegionExtractor};
use crate::source::{decode, Frame, FrameSource, RawFrame};
use crate::vlad::{Codebook, VladEncoder};

/// Set by the Ctrl-C handler; every running pipeline stops its source when it is.
pub static INTERRUPTED: AtomicBool = AtomicBool::new(false);

/// What the pipeline produces per frame.
#[derive(Debug, Clone)]
pub enum Product {
    /// The stacked regional descriptors (`rows x dim`), for codebook training.
    Rows,
    /// The VLAD descriptor.
    Descriptor(Arc<Codebook>),
}

/// Milliseconds each stage spent on one frame, and the time it waited in queues.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct FrameTimes {
    pub decode: f64,
    pub cnn: f64,
    pub regions: f64,
    pub vlad: f64,
    /// Time spent in channels between stages (waiting for a free worker).
    pub queued: f64,
}

/// One frame on its way through the stages; delivered to the sink in input order.
#[derive(Debug, Default)]
pub struct Item {
    /// Position among the frames the source emitted (0-based).
    pub seq: usize,
    pub frame: Frame,
    /// Region-layer activations, CHW per layer, concatenated.
    pub features: Vec<f32>,
    /// Selected regions and their descriptors, per layer.
    pub layers: Vec<LayerRegions>,
    /// Stacked regional descriptors.
    pub rows: Vec<f32>,
    /// The VLAD descriptor (empty for [`Product::Rows`]).
    pub descriptor: Vec<f32>,
    pub times: FrameTimes,
    raw: Option<RawFrame>,
    error: Option<Error>,
    sent: Option<Instant>,
}

/// Workers per stage.
#[derive(Debug, Clone, Copy)]
pub struct Options {
    pub decoders: usize,
    pub cnn: usize,
    pub regions: usize,
    pub vlad: usize,
    /// Threads inside each CNN worker's convolutions.
    pub cnn_threads: usize,
    /// Frames that cannot be decoded are reported to `on_skip` and left out, instead of
    /// stopping the pass.
    pub skip_bad_frames: bool,
}

impl Options {
    /// A default split for this machine: one worker per stage, the CNN using every core.
    pub fn for_machine() -> Options {
        let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
        Options { decoders: 1, cnn: 1, regions: 1, vlad: 1, cnn_threads: cores, skip_bad_frames: false }
    }
}

/// Totals of one pass.
#[derive(Debug, Clone, Copy, Default)]
pub struct Stats {
    pub frames: usize,
    pub wall_s: f64,
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

fn waited(item: &mut Item) {
    if let Some(t) = item.sent.take() {
        item.times.queued += ms(t);
    }
}

/// Runs a stage: `workers` threads, each with its own state from `init`, applying
/// `work` to every item without an error.
fn stage<'s, S, I, W>(
    s: &'s std::thread::Scope<'s, '_>,
    workers: usize,
    rx: Receiver<Item>,
    tx: Sender<Item>,
    init: I,
    work: W,
) where
    I: Fn() -> S + Sync + Send + 's,
    W: Fn(&mut S, &mut Item) -> Result<()> + Sync + Send + 's,
    S: 's,
{
    let init = Arc::new(init);
    let work = Arc::new(work);
    for _ in 0..workers.max(1) {
        let (rx, tx, init, work) = (rx.clone(), tx.clone(), init.clone(), work.clone());
        s.spawn(move || {
            let mut state = init();
            for mut item in rx {
                waited(&mut item);
                if item.error.is_none() {
                    if let Err(e) = work(&mut state, &mut item) {
                        item.error = Some(e);
                    }
                }
                item.sent = Some(Instant::now());
                if tx.send(item).is_err() {
                    break;
                }
            }
        });
    }
}

/// Streams the frames of `source` whose index passes `keep` through the stages,
/// calling `sink` with each finished item in input order. Returns after every
/// delivered frame; a source, stage or sink error (or Ctrl-C) comes back then.
#[allow(clippy::too_many_arguments)]
pub fn run(
    source: &dyn FrameSource,
    keep: &(dyn Fn(usize) -> bool + Sync),
    spec: Arc<EncoderSpec>,
    product: Product,
    opts: Options,
    progress: &indicatif::ProgressBar,
    mut sink: impl FnMut(&Item) -> Result<()>,
    on_skip: &mut dyn FnMut(&Error),
) -> Result<Stats> {
    let start = Instant::now();
    let stop = AtomicBool::new(false);
    let source_error: Mutex<Option<Error>> = Mutex::new(None);
    let depth = 2 * (opts.decoders + opts.cnn + opts.regions + opts.vlad).max(1);
    let (pool_tx, pool_rx) = bounded::<Item>(4 * depth);
    let (job_tx, job_rx) = bounded::<Item>(depth);
    let (dec_tx, dec_rx) = bounded::<Item>(depth);
    let (cnn_tx, cnn_rx) = bounded::<Item>(depth);
    let (reg_tx, reg_rx) = bounded::<Item>(depth);
    let (out_tx, out_rx) = bounded::<Item>(depth);

    let mut first_error: Option<Error> = None;
    let mut delivered = 0usize;
    std::thread::scope(|s| {
        // Source: streams raw frames in order.
        {
            let (stop, source_error, pool_rx) = (&stop, &source_error, pool_rx.clone());
            s.spawn(move || {
                let mut seq = 0usize;
                let res = source.stream(keep, &mut |raw| {
                    if stop.load(Ordering::Relaxed) || INTERRUPTED.load(Ordering::Relaxed) {
                        return false;
                    }
                    let mut item = pool_rx.try_recv().unwrap_or_default();
                    item.seq = seq;
                    seq += 1;
                    item.times = FrameTimes::default();
                    item.raw = Some(raw);
                    item.error = None;
                    item.sent = Some(Instant::now());
                    job_tx.send(item).is_ok()
                });
                if let Err(e) = res {
                    *source_error.lock().unwrap_or_else(|p| p.into_inner()) = Some(e);
                }
            });
        }
        drop(pool_rx);

        stage(
            s,
            opts.decoders,
            job_rx,
            dec_tx,
            || (),
            |_, item: &mut Item| {
                let t = Instant::now();
                let raw = item.raw.take().expect("source sets raw");
                decode(&raw, &mut item.frame)?;
                item.times.decode = ms(t);
                Ok(())
            },
        );

        let spec_c = spec.clone();
        let threads = opts.cnn_threads.max(1);
        stage(s, opts.cnn, dec_rx, cnn_tx, move || spec_c.network.workspace(), {
            let spec = spec.clone();
            move |ws: &mut Workspace, item: &mut Item| {
                let t = Instant::now();
                let f = &item.frame;
                spec.cnn(ws, &f.rgb, f.width, f.height, threads, &mut item.features);
                item.times.cnn = ms(t);
                Ok(())
            }
        });

        stage(s, opts.regions, cnn_rx, reg_tx, RegionExtractor::new, {
            let spec = spec.clone();
            move |ex: &mut RegionExtractor, item: &mut Item| {
                let t = Instant::now();
                spec.regions(ex, &item.features, &mut item.layers, &mut item.rows);
                item.times.regions = ms(t);
                Ok(())
            }
        });

        stage(s, opts.vlad, reg_rx, out_tx, VladEncoder::new, {
            let product = product.clone();
            move |enc: &mut VladEncoder, item: &mut Item| {
                if let Product::Descriptor(cb) = &product {
                    let t = Instant::now();
                    item.descriptor.resize(cb.descriptor_len(), 0.0);
                    enc.encode(cb, &item.rows, &mut item.descriptor);
                    item.times.vlad = ms(t);
                }
                Ok(())
            }
        });

        // The sink: re-order, deliver, recycle.
        let fatal = |e: &Error| !(opts.skip_bad_frames && matches!(e, Error::Image { .. } | Error::Message { .. }));
        let mut pending: BTreeMap<usize, Item> = BTreeMap::new();
        let mut next = 0usize;
        for mut item in out_rx {
            waited(&mut item);
            pending.insert(item.seq, item);
            while let Some(mut item) = pending.remove(&next) {
                next += 1;
                if first_error.is_some() {
                    continue;
                }
                let res = match item.error.take() {
                    Some(e @ (Error::Image { .. } | Error::Message { .. })) if opts.skip_bad_frames => {
                        on_skip(&e);
                        let _ = pool_tx.try_send(item);
                        continue;
                    }
                    Some(e) => Err(e),
                    None => {
                        progress.inc(1);
                        sink(&item)
                    }
                };
                match res {
                    Ok(()) => delivered += 1,
                    Err(e) => {
                        stop.store(true, Ordering::Relaxed);
                        first_error = Some(e);
                    }
                }
                let _ = pool_tx.try_send(item);
            }
            // A later frame's error stops the source at once; it is reported only if no
            // earlier frame fails.
            if pending.values().any(|i| i.error.as_ref().is_some_and(fatal)) {
                stop.store(true, Ordering::Relaxed);
            }
        }
        if first_error.is_none() {
            first_error = pending.into_values().find_map(|mut i| i.error.take().filter(|e| fatal(e)));
        }
    });
    if let Some(e) = first_error {
        return Err(e);
    }
    if let Some(e) = source_error.into_inner().unwrap_or_else(|p| p.into_inner()) {
        return Err(e);
    }
    if INTERRUPTED.load(Ordering::Relaxed) {
        return Err(Error::Interrupted { frames: delivered });
    }
    Ok(Stats { frames: delivered, wall_s: start.elapsed().as_secs_f64() })
}
