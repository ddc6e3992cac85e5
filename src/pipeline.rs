//! The streaming pipeline. Frames flow one way through stages joined by bounded
//! channels, each stage with its own number of workers:
//!
//! ```text
//! source -> decode xD -> cnn xC -> regions xR -> vlad xV -> re-order -> sink
//! ```
//!
//! One [`EncodedFrame`] per frame carries everything the stages fill in (pixels, activations,
//! regions, descriptor, times); items are recycled through a pool, so in steady state
//! no stage allocates. Bounded channels give backpressure: memory stays flat whatever
//! the length of the log. The first error (or an interrupt) stops the source; what is
//! in flight drains; the sink receives every frame before the failing one, and the
//! error comes back after them. Matching, the sequence stage and the outputs run on
//! the caller's thread, in the sink (see `matching`).

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use crossbeam_channel::{bounded, Receiver, Sender};

use crate::cnn::Workspace;
use crate::encoder::EncoderNetwork;
use crate::error::{Error, Result};
use crate::regions::{LayerRegions, RegionExtractor};
use crate::source::{decode_for, Fit, Frame, FrameSource, RawFrame};
use crate::timing::{ms_since as ms, FrameTimes};
use crate::vlad::{Codebook, VladEncoder};

/// Set by the signal handler; every running pipeline (by default) stops its source
/// when it is.
pub static INTERRUPTED: AtomicBool = AtomicBool::new(false);

/// Set by a second signal: frames still in flight are dropped instead of delivered, so
/// the outputs are closed at once (still completely).
pub static ABANDON: AtomicBool = AtomicBool::new(false);

/// The cores this process may use: the one place camal asks the machine.
pub fn cores() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}

/// What the pipeline produces per frame.
#[derive(Debug, Clone)]
pub enum Product {
    /// The stacked regional descriptors (`rows x dim`), for codebook training.
    Rows,
    /// The VLAD descriptor.
    Descriptor(Arc<Codebook>),
}

/// One frame on its way through the stages; delivered to the sink in input order.
#[derive(Debug, Default)]
pub struct EncodedFrame {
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

/// Workers per stage, and how a pass treats bad frames and interrupts.
#[derive(Debug, Clone, Copy)]
pub struct Options {
    pub decoders: usize,
    pub cnn: usize,
    pub regions: usize,
    pub vlad: usize,
    /// Threads inside each CNN worker's convolutions.
    pub cnn_threads: usize,
    /// Frames that cannot be decoded are reported as [`Event::Skipped`] and left out,
    /// instead of stopping the pass.
    pub skip_bad_frames: bool,
    /// The flag that interrupts the pass (the signal handler's, unless a test or an
    /// embedding program brings its own).
    pub interrupt: &'static AtomicBool,
}

/// How the CNN stage spends the cores.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum CnnMode {
    /// One single-threaded CNN worker per core, each on its own frame: the most frames
    /// per second over a log (`camal bench` measures both modes; on 2 cores this one
    /// streamed 1.07-1.32x the frames of `latency`, since small convolutions do not
    /// split well over threads).
    #[default]
    Throughput,
    /// One CNN worker whose convolutions use every core: each frame's features come
    /// soonest (one frame's latency, as for a live robot), at fewer frames per second.
    Latency,
}

impl std::str::FromStr for CnnMode {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "throughput" => Ok(CnnMode::Throughput),
            "latency" => Ok(CnnMode::Latency),
            _ => Err(format!("{s:?} is not \"throughput\" or \"latency\"")),
        }
    }
}

impl Default for Options {
    /// One worker per stage but the CNN, which runs in [`CnnMode::Throughput`].
    fn default() -> Self {
        Options::new(CnnMode::Throughput, [0; 5], false)
    }
}

impl Options {
    /// Workers `[decoders, cnn, regions, vlad, cnn_threads]`, 0 meaning what `mode`
    /// gives on this machine (the CNN's workers and threads) or 1 (the other stages).
    pub fn new(mode: CnnMode, workers: [usize; 5], skip_bad_frames: bool) -> Options {
        let [decoders, cnn, regions, vlad, cnn_threads] = workers;
        let cores = cores();
        let cnn = match (cnn, mode) {
            (0, CnnMode::Throughput) => cores,
            (0, CnnMode::Latency) => 1,
            (n, _) => n,
        };
        Options {
            // One decoder per core: a decoder waiting for a frame costs nothing, and the
            // bounded channels keep decoding from running ahead of the CNN; with HD
            // frames (a JPEG decode costs about a CNN worker's frame), as many run as
            // the cores the CNN leaves allow.
            decoders: if decoders == 0 { cores } else { decoders },
            cnn,
            regions: regions.max(1),
            vlad: vlad.max(1),
            cnn_threads: if cnn_threads == 0 { (cores / cnn).max(1) } else { cnn_threads },
            skip_bad_frames,
            interrupt: &INTERRUPTED,
        }
    }
}

/// What a pass runs over and what it produces.
pub struct EncodePass<'a> {
    pub source: &'a dyn FrameSource,
    /// Which of the source's frames to read, by index.
    pub keep: &'a (dyn Fn(usize) -> bool + Sync),
    pub spec: Arc<EncoderNetwork>,
    pub product: Product,
}

/// Progress of a pass, for a progress bar or a log.
#[derive(Debug)]
pub enum Event<'a> {
    /// A frame reached the sink.
    Delivered,
    /// A frame could not be decoded and was left out (`skip_bad_frames`).
    Skipped(&'a Error),
}

/// Totals of one pass.
#[derive(Debug, Clone, Copy, Default)]
pub struct Stats {
    pub frames: usize,
    pub wall_s: f64,
}

fn waited(item: &mut EncodedFrame) {
    if let Some(t) = item.sent.take() {
        item.times.queued += ms(t);
    }
}

/// Runs a stage: `workers` threads, each with its own state from `init`, applying
/// `work` to every item without an error.
fn stage<'s, S, I, W>(
    s: &'s std::thread::Scope<'s, '_>,
    workers: usize,
    rx: Receiver<EncodedFrame>,
    tx: Sender<EncodedFrame>,
    init: I,
    work: W,
) where
    I: Fn() -> S + Sync + Send + 's,
    W: Fn(&mut S, &mut EncodedFrame) -> Result<()> + Sync + Send + 's,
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

/// Streams the frames of the pass's source through the stages, calling `sink` with
/// each finished item in input order and `events` as frames are delivered or skipped.
/// Returns after every delivered frame; a source, stage or sink error (or an
/// interrupt) comes back then.
pub fn run(
    pass: EncodePass<'_>,
    opts: &Options,
    mut sink: impl FnMut(&EncodedFrame) -> Result<()>,
    events: &mut dyn FnMut(Event<'_>),
) -> Result<Stats> {
    let EncodePass { source, keep, spec, product } = pass;
    let interrupt = opts.interrupt;
    let start = Instant::now();
    let stop = AtomicBool::new(false);
    let source_error: Mutex<Option<Error>> = Mutex::new(None);
    // Every item in flight carries its buffers (a decoded image, activations, regional
    // rows: megabytes), so the channels hold about one item per worker downstream: enough
    // to keep each stage fed, and memory flat.
    let depth = (opts.decoders + opts.cnn + opts.regions + opts.vlad).max(2);
    let (pool_tx, pool_rx) = bounded::<EncodedFrame>(4 * depth);
    let (job_tx, job_rx) = bounded::<EncodedFrame>(depth);
    let (dec_tx, dec_rx) = bounded::<EncodedFrame>(depth);
    let (cnn_tx, cnn_rx) = bounded::<EncodedFrame>(depth);
    let (reg_tx, reg_rx) = bounded::<EncodedFrame>(depth);
    let (out_tx, out_rx) = bounded::<EncodedFrame>(depth);

    let mut first_error: Option<Error> = None;
    let mut delivered = 0usize;
    std::thread::scope(|s| {
        // Source: streams raw frames in order.
        {
            let (stop, source_error, pool_rx) = (&stop, &source_error, pool_rx.clone());
            s.spawn(move || {
                let mut seq = 0usize;
                let res = source.stream(keep, &mut |raw| {
                    if stop.load(Ordering::Relaxed) || interrupt.load(Ordering::Relaxed) {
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

        // Frames much larger than the CNN's input are reduced while decoding.
        let fit = Fit { width: spec.input.width, height: spec.input.height };
        stage(
            s,
            opts.decoders,
            job_rx,
            dec_tx,
            || (),
            move |_, item: &mut EncodedFrame| {
                let t = Instant::now();
                let raw = item.raw.take().expect("source sets raw");
                let decoded = decode_for(&raw, &mut item.frame, Some(fit));
                crate::source::recycle(raw);
                decoded?;
                item.times.decode = ms(t);
                Ok(())
            },
        );

        let spec_c = spec.clone();
        let threads = opts.cnn_threads.max(1);
        stage(s, opts.cnn, dec_rx, cnn_tx, move || spec_c.network.workspace(), {
            let spec = spec.clone();
            move |ws: &mut Workspace, item: &mut EncodedFrame| {
                let t = Instant::now();
                let f = &item.frame;
                spec.cnn(ws, &f.rgb, f.width, f.height, threads, &mut item.features);
                item.times.cnn = ms(t);
                Ok(())
            }
        });

        stage(s, opts.regions, cnn_rx, reg_tx, Vec::new, {
            let spec = spec.clone();
            move |ex: &mut Vec<RegionExtractor>, item: &mut EncodedFrame| {
                let t = Instant::now();
                spec.regions(ex, &item.features, &mut item.layers, &mut item.rows);
                item.times.regions = ms(t);
                Ok(())
            }
        });

        stage(s, opts.vlad, reg_rx, out_tx, VladEncoder::new, {
            let product = product.clone();
            move |enc: &mut VladEncoder, item: &mut EncodedFrame| {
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
        let mut pending: BTreeMap<usize, EncodedFrame> = BTreeMap::new();
        let mut next = 0usize;
        for mut item in out_rx {
            waited(&mut item);
            pending.insert(item.seq, item);
            while let Some(mut item) = pending.remove(&next) {
                next += 1;
                if first_error.is_some() || (interrupt.load(Ordering::Relaxed) && ABANDON.load(Ordering::Relaxed)) {
                    let _ = pool_tx.try_send(item);
                    continue;
                }
                let res = match item.error.take() {
                    Some(e @ (Error::Image { .. } | Error::Message { .. })) if opts.skip_bad_frames => {
                        events(Event::Skipped(&e));
                        let _ = pool_tx.try_send(item);
                        continue;
                    }
                    Some(e) => Err(e),
                    None => {
                        events(Event::Delivered);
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
    if interrupt.load(Ordering::Relaxed) {
        return Err(Error::Interrupted { frames: delivered });
    }
    Ok(Stats { frames: delivered, wall_s: start.elapsed().as_secs_f64() })
}

#[cfg(test)]
mod tests {
    //! The pipeline on small fake stages: an in-memory source of tiny PNGs (some
    //! corrupt), a one-convolution network, regions as the product.

    use std::path::PathBuf;
    use std::sync::atomic::AtomicUsize;

    use super::*;
    use crate::cnn::spec::{Activation, ChannelOrder, InputSpec, LayerSpec, NetworkSpec, Op, Padding};
    use crate::cnn::{Network, WeightSource};
    use crate::encoder::LayerSetting;
    use crate::source::Payload;

    struct Ones;

    impl WeightSource for Ones {
        fn get(&mut self, name: &str) -> Option<(Vec<usize>, Vec<f32>)> {
            name.ends_with(".weight").then(|| (vec![4, 3, 3, 3], vec![0.05; 108]))
        }
    }

    fn spec() -> Arc<EncoderNetwork> {
        let input = InputSpec {
            height: 16,
            width: 16,
            channel_order: ChannelOrder::Rgb,
            mean: [0.0; 3],
            std: [1.0 / 255.0; 3],
        };
        let net = NetworkSpec {
            name: "tiny".into(),
            input: input.clone(),
            layers: vec![LayerSpec {
                name: "c".into(),
                inputs: vec!["input".into()],
                op: Op::Conv {
                    out_channels: 4,
                    kernel: [3, 3],
                    stride: [1, 1],
                    padding: Padding::Explicit([1; 4]),
                    groups: 1,
                    bias: false,
                    batch_norm: None,
                    activation: Activation::Relu,
                },
            }],
        };
        let network = Network::build(&net, &mut Ones, 16, 16, &["c".to_string()]).unwrap();
        let layers = [LayerSetting { name: "c".into(), scale: 1.0 }];
        Arc::new(EncoderNetwork::from_network(network, input, &layers, 5, "tiny".into()).unwrap())
    }

    /// `n` frames as files in a temporary folder; those in `bad` are not images.
    struct Frames {
        _dir: tempfile::TempDir,
        files: Vec<PathBuf>,
        /// Stop emitting (as a damaged log would) after this many frames.
        damaged_after: Option<usize>,
    }

    impl Frames {
        fn new(n: usize, bad: &[usize]) -> Frames {
            let dir = tempfile::tempdir().unwrap();
            let files = (0..n)
                .map(|i| {
                    let p = dir.path().join(format!("{i:03}.png"));
                    if bad.contains(&i) {
                        std::fs::write(&p, b"not a png").unwrap();
                    } else {
                        let img = image::RgbImage::from_fn(12, 10, |x, y| {
                            image::Rgb([(x * 20 + i as u32) as u8, (y * 25) as u8, (i * 7) as u8])
                        });
                        img.save(&p).unwrap();
                    }
                    p
                })
                .collect();
            Frames { _dir: dir, files, damaged_after: None }
        }
    }

    impl FrameSource for Frames {
        fn describe(&self) -> String {
            "frames".into()
        }
        fn len_hint(&self) -> Option<usize> {
            Some(self.files.len())
        }
        fn fingerprint(&self) -> String {
            String::new()
        }
        fn stream(&self, keep: &dyn Fn(usize) -> bool, emit: &mut dyn FnMut(RawFrame) -> bool) -> Result<()> {
            for (i, p) in self.files.iter().enumerate() {
                if self.damaged_after == Some(i) {
                    return Err(Error::Damaged { path: "frames".into(), frames: i, reason: "cut".into() });
                }
                if keep(i)
                    && !emit(RawFrame {
                        index: i,
                        stamp_ns: i as i64,
                        name: "f".into(),
                        payload: Payload::File(p.clone()),
                    })
                {
                    break;
                }
            }
            Ok(())
        }
    }

    fn options(workers: usize, skip: bool, interrupt: &'static AtomicBool) -> Options {
        let mut o = Options::new(CnnMode::Throughput, [workers, workers, workers, workers, 1], skip);
        o.interrupt = interrupt;
        o
    }

    /// Runs a pass, returning the delivered frame indices, skipped count and result.
    fn run_pass(
        src: &Frames,
        opts: &Options,
        mut on_item: impl FnMut(&EncodedFrame) -> Result<()>,
    ) -> (Vec<usize>, usize, Result<Stats>) {
        let mut seen = Vec::new();
        let mut skipped = 0;
        let pass = EncodePass { source: src, keep: &|_| true, spec: spec(), product: Product::Rows };
        let res = run(
            pass,
            opts,
            |item| {
                seen.push(item.frame.index);
                on_item(item)
            },
            &mut |e| {
                if let Event::Skipped(_) = e {
                    skipped += 1
                }
            },
        );
        (seen, skipped, res)
    }

    static NEVER: AtomicBool = AtomicBool::new(false);

    #[test]
    fn cnn_modes_split_the_cores_and_explicit_counts_win() {
        let cores = cores();
        let t = Options::new(CnnMode::Throughput, [0; 5], false);
        assert_eq!((t.cnn, t.cnn_threads, t.decoders), (cores, 1, cores));
        let l = Options::new(CnnMode::Latency, [0; 5], false);
        assert_eq!((l.cnn, l.cnn_threads), (1, cores));
        let set = Options::new(CnnMode::Latency, [0, 3, 0, 0, 5], false);
        assert_eq!((set.cnn, set.cnn_threads), (3, 5));
    }

    #[test]
    fn frames_arrive_in_order_with_several_workers_per_stage() {
        let src = Frames::new(40, &[]);
        for workers in [1, 2, 3] {
            let (seen, skipped, res) = run_pass(&src, &options(workers, false, &NEVER), |item| {
                assert_eq!(item.rows.len(), 5 * 4, "N rows of K channels");
                Ok(())
            });
            assert_eq!(res.unwrap().frames, 40);
            assert_eq!(seen, (0..40).collect::<Vec<_>>(), "{workers} workers per stage");
            assert_eq!(skipped, 0);
        }
    }

    #[test]
    fn the_first_bad_frame_stops_the_pass_after_every_frame_before_it() {
        let src = Frames::new(30, &[11, 17]);
        let (seen, _, res) = run_pass(&src, &options(3, false, &NEVER), |_| Ok(()));
        assert_eq!(seen, (0..11).collect::<Vec<_>>());
        let e = res.unwrap_err();
        assert!(matches!(&e, Error::Image { path, .. } if path.ends_with("011.png")), "{e}");
    }

    #[test]
    fn a_sink_error_stops_the_pass_and_comes_back() {
        let src = Frames::new(30, &[]);
        let (seen, _, res) = run_pass(&src, &options(2, false, &NEVER), |item| {
            if item.frame.index == 7 {
                Err(Error::Usage("sink says no".into()))
            } else {
                Ok(())
            }
        });
        assert_eq!(seen, (0..8).collect::<Vec<_>>(), "the failing frame was delivered, nothing after it");
        assert!(matches!(res, Err(Error::Usage(m)) if m == "sink says no"));
    }

    #[test]
    fn bad_frames_are_skipped_and_counted_when_asked() {
        let src = Frames::new(25, &[3, 4, 20]);
        let (seen, skipped, res) = run_pass(&src, &options(2, true, &NEVER), |_| Ok(()));
        assert_eq!(res.unwrap().frames, 22);
        assert_eq!(skipped, 3);
        let expected: Vec<usize> = (0..25).filter(|i| ![3, 4, 20].contains(i)).collect();
        assert_eq!(seen, expected, "indices keep their source positions");
    }

    #[test]
    fn a_damaged_source_delivers_the_frames_before_the_damage() {
        let mut src = Frames::new(20, &[]);
        src.damaged_after = Some(13);
        let (seen, _, res) = run_pass(&src, &options(2, false, &NEVER), |_| Ok(()));
        assert_eq!(seen, (0..13).collect::<Vec<_>>());
        assert!(matches!(res, Err(Error::Damaged { frames: 13, .. })));
    }

    #[test]
    fn an_interrupt_drains_the_frames_in_flight_in_order() {
        static STOP: AtomicBool = AtomicBool::new(false);
        let src = Frames::new(200, &[]);
        let delivered = AtomicUsize::new(0);
        let (seen, _, res) = run_pass(&src, &options(2, false, &STOP), |item| {
            if item.frame.index == 5 {
                STOP.store(true, Ordering::SeqCst);
            }
            delivered.fetch_add(1, Ordering::SeqCst);
            Ok(())
        });
        let n = seen.len();
        assert!((6..200).contains(&n), "stopped early, after the frames in flight: {n}");
        assert_eq!(seen, (0..n).collect::<Vec<_>>(), "no frame lost or reordered while draining");
        assert!(matches!(res, Err(Error::Interrupted { frames }) if frames == n));
    }
}
