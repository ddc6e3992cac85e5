//! The Rerun review of a run: zero or more recordings, or nothing when none is asked
//! for (or camal was built without the `rerun` feature, in which case asking only
//! warns).
//!
//! Each recording is written on its own thread, fed through bounded channels. A saved
//! recording is complete: when its thread is behind, the pipeline waits for it. A live
//! one (`--rerun-connect`, `--rerun-spawn`) never holds the pipeline up: its pictures
//! (query, attention, references, candidates) are sent for at most [`LIVE_FPS`] frames
//! a second, which is what a person watching can follow, and dropped when its thread
//! is behind all the same; the facts (scores, matches, timing, failures) are sent for
//! every frame. The run says how many frames went without pictures.

#[cfg(feature = "rerun")]
use std::sync::Arc;

#[cfg(feature = "rerun")]
use crossbeam_channel::{bounded, Receiver, Sender, TrySendError};

#[cfg(feature = "rerun")]
use super::LIVE_FPS;
use super::{MatchView, QueryFrame, RerunTarget};
use crate::cnn::Shape;
use crate::error::Result;
use crate::eval::PrCurve;
use crate::matcher::Candidate;
#[cfg(feature = "rerun")]
use crate::source;
use crate::source::FrameSource;

#[cfg(feature = "rerun")]
use super::rerun::{AttentionView, QueryView, References, RerunSink, Setup};

/// What the review needs to know about a run before it starts.
pub struct RecordingSetup<'a> {
    pub layer_names: &'a [String],
    pub shapes: &'a [Shape],
    /// About how many queries the drive has.
    pub expected_queries: usize,
    /// The query log's clock, as a timeline name (None: the source has no clock).
    pub clock: Option<&'static str>,
    /// Whether correctness is known.
    pub has_truth: bool,
    /// With positions: the reference route, for the map (empty: no map).
    pub route: Vec<super::MapPoint>,
}

/// Zero or more open recordings.
#[derive(Default)]
pub struct RerunRecordings {
    #[cfg(feature = "rerun")]
    workers: Vec<Worker>,
    #[cfg(feature = "rerun")]
    shapes: Vec<Shape>,
    #[cfg(feature = "rerun")]
    references: usize,
    #[cfg(feature = "rerun")]
    pooled: Vec<f32>,
    /// Query pictures handed back by the review threads, to be filled again.
    #[cfg(feature = "rerun")]
    spare: Option<Receiver<Arc<QueryView>>>,
    #[cfg(feature = "rerun")]
    grid: Vec<f32>,
    #[cfg(feature = "rerun")]
    frames: usize,
}

/// What a review thread is told, in order.
#[cfg(feature = "rerun")]
enum Fact {
    /// A query's answer, and whether its pictures are to be drawn.
    Match(Box<MatchView>, bool),
    Scores(usize, Vec<f32>),
    Finish(Box<Ending>),
}

#[cfg(feature = "rerun")]
struct Ending {
    curves: Vec<(String, PrCurve, f64)>,
    summary: String,
}

/// One recording's thread and its channels.
#[cfg(feature = "rerun")]
struct Worker {
    what: String,
    lossless: bool,
    frames: Option<Sender<Arc<QueryView>>>,
    facts: Option<Sender<Fact>>,
    /// When the last picture went to a live recording.
    last_picture: Option<std::time::Instant>,
    /// Whether frame `seq` got its pictures, at `seq % PICTURED`.
    pictured: Vec<bool>,
    handle: Option<std::thread::JoinHandle<Result<usize>>>,
}

/// How far behind (queued facts) a live recording's thread may be before it logs a
/// query's answer without pictures.
#[cfg(feature = "rerun")]
const BEHIND: usize = 16;

/// Frames between a query's picture and its answer are far fewer than this (a matcher
/// block and the sequence lag).
#[cfg(feature = "rerun")]
const PICTURED: usize = 4096;

#[cfg(feature = "rerun")]
impl Worker {
    /// Closes the channels and waits for the thread: frames thinned, or its error.
    fn close(&mut self) -> Option<Result<usize>> {
        self.frames.take();
        self.facts.take();
        let h = self.handle.take()?;
        if !self.lossless {
            // A viewer that went away must not hold the run (or a signal) up: the gRPC
            // client waits for ever on a full queue. Give it a while, then leave its
            // thread behind; the process ends without it.
            // After a signal the user is waiting for the process to end: a second at most.
            let start = std::time::Instant::now();
            let limit = || {
                if crate::pipeline::INTERRUPTED.load(std::sync::atomic::Ordering::Relaxed) {
                    LIVE_CLOSE_SIGNALLED
                } else {
                    LIVE_CLOSE
                }
            };
            while !h.is_finished() && start.elapsed() < limit() {
                std::thread::sleep(std::time::Duration::from_millis(20));
            }
            if !h.is_finished() {
                eprintln!(
                    "warning: Rerun ({}): the viewer did not take the end of the recording within {} s (is it still \
                     running?); every other output is complete",
                    self.what,
                    limit().as_secs()
                );
                return Some(Ok(0));
            }
        }
        Some(h.join().unwrap_or_else(|_| {
            Err(crate::error::Error::Rerun {
                what: format!("{}: the recording thread failed", self.what),
                source: "panic".into(),
            })
        }))
    }
}

#[cfg(feature = "rerun")]
impl Drop for Worker {
    /// A run that stopped without [`RerunRecordings::finish`] still closes its recordings.
    fn drop(&mut self) {
        if let Some(Err(e)) = self.close() {
            eprintln!("warning: {e}");
        }
    }
}

/// How long a live recording may take to close once the run is over.
#[cfg(feature = "rerun")]
const LIVE_CLOSE: std::time::Duration = std::time::Duration::from_secs(10);

/// How long, after a signal.
#[cfg(feature = "rerun")]
const LIVE_CLOSE_SIGNALLED: std::time::Duration = std::time::Duration::from_secs(1);

/// Whether a viewer listens where `url` (a `rerun+http://HOST:PORT/proxy` URL; None:
/// the local default) points: a TCP connection within a second, else why not. A
/// viewer that is not there is a warning, never a run that waits for it.
#[cfg(feature = "rerun")]
fn viewer_listens(url: Option<&str>) -> std::result::Result<(), String> {
    use std::net::ToSocketAddrs;
    let url = url.unwrap_or("rerun+http://127.0.0.1:9876/proxy");
    let (scheme, rest) = url.split_once("://").unwrap_or(("rerun+http", url));
    let authority = rest.split('/').next().unwrap_or_default();
    let default_port = if scheme.ends_with('s') { 443 } else { 9876 };
    let addr = match authority.rsplit_once(':') {
        Some((_, port)) if port.parse::<u16>().is_ok() && !authority.ends_with(']') => authority.to_string(),
        _ => format!("{authority}:{default_port}"),
    };
    // A name that does not resolve here is left to the SDK to report.
    let Ok(addrs) = addr.to_socket_addrs() else { return Ok(()) };
    let mut last = None;
    for a in addrs {
        match std::net::TcpStream::connect_timeout(&a, std::time::Duration::from_secs(1)) {
            Ok(_) => return Ok(()),
            Err(e) => last = Some(format!("{addr}: {e}")),
        }
    }
    last.map_or(Ok(()), Err)
}

#[cfg(feature = "rerun")]
fn describe(t: &RerunTarget) -> String {
    match t {
        RerunTarget::Save(p) => p.display().to_string(),
        RerunTarget::Connect(Some(url)) => format!("the viewer at {url}"),
        RerunTarget::Connect(None) => "the viewer".into(),
        RerunTarget::Spawn => "the spawned viewer".into(),
    }
}

/// The review thread: logs what arrives until told to finish or left alone.
#[cfg(feature = "rerun")]
fn run(
    mut sink: RerunSink,
    frames: Receiver<Arc<QueryView>>,
    facts: Receiver<Fact>,
    spare: Sender<Arc<QueryView>>,
    lossless: bool,
) -> Result<usize> {
    let never = crossbeam_channel::never();
    let mut frames_open = true;
    let mut ending = None;
    loop {
        let frames_rx = if frames_open { &frames } else { &never };
        crossbeam_channel::select! {
            recv(facts) -> f => match f {
                Ok(Fact::Match(m, pictures)) => sink.log_match(&m, pictures && (lossless || facts.len() < BEHIND))?,
                Ok(Fact::Scores(seq, row)) => sink.add_scores(seq, &row),
                Ok(Fact::Finish(e)) => {
                    ending = Some(e);
                    break;
                }
                Err(_) => break,
            },
            recv(frames_rx) -> q => match q {
                Ok(q) => {
                    sink.log_query(&q)?;
                    let _ = spare.try_send(q);
                }
                Err(_) => frames_open = false,
            },
        }
    }
    while let Ok(q) = frames.try_recv() {
        sink.log_query(&q)?;
    }
    let thinned = sink.thinned();
    let Ending { curves, summary } =
        ending.map(|e| *e).unwrap_or(Ending { curves: Vec::new(), summary: String::new() });
    let curves: Vec<(&str, &PrCurve, f64)> = curves.iter().map(|(n, c, a)| (n.as_str(), c, *a)).collect();
    sink.finish(&curves, &summary)?;
    Ok(thinned)
}

impl RerunRecordings {
    /// Opens a recording per target, each on its own thread; reads the reference
    /// traverse once for the pictures of matched references.
    pub fn open(
        targets: &[RerunTarget],
        reference: &dyn FrameSource,
        setup: RecordingSetup<'_>,
    ) -> Result<RerunRecordings> {
        if targets.is_empty() {
            return Ok(RerunRecordings::default());
        }
        #[cfg(feature = "rerun")]
        {
            let mut refs = References::default();
            let mut err = None;
            let mut failed = None;
            // Thumbnails are at most 320 pixels wide: a camera-size reference frame is
            // decoded for that (a DCT-scaled JPEG, a reduced raw image), at a fraction of
            // a full decode; smaller frames decode as they are.
            let thumbnail = source::Fit { width: 320, height: 320 };
            reference.stream(&|_| true, &mut |raw| {
                let mut f = source::Frame::default();
                let pushed = match source::decode_for(&raw, &mut f, Some(thumbnail)) {
                    Ok(()) => refs.push(Some(&f)),
                    Err(e) => {
                        // Keep indices aligned with the traverse; the frame has no picture.
                        err.get_or_insert(e);
                        refs.push(None)
                    }
                };
                if let Err(e) = pushed {
                    failed = Some(e);
                    return false;
                }
                true
            })?;
            if let Some(e) = failed {
                return Err(e);
            }
            if let Some(e) = err {
                eprintln!("warning: some reference pictures for the recording could not be made: {e}");
            }
            let refs = Arc::new(refs);
            let (spare_tx, spare_rx) = bounded(8);
            let mut workers = Vec::new();
            for t in targets {
                if let RerunTarget::Connect(url) = t {
                    if let Err(why) = viewer_listens(url.as_deref()) {
                        eprintln!(
                            "warning: Rerun: no viewer listens at {} ({why}); the run goes on without the live \
                             review (start `rerun` first, or leave out --rerun-connect)",
                            url.as_deref().unwrap_or("the default address")
                        );
                        continue;
                    }
                }
                let live = !matches!(t, RerunTarget::Save(_));
                let sink = RerunSink::open(
                    t,
                    Setup {
                        layer_names: setup.layer_names.to_vec(),
                        shapes: setup.shapes.to_vec(),
                        references: refs.clone(),
                        expected_queries: setup.expected_queries.max(1),
                        clock: setup.clock,
                        has_truth: setup.has_truth,
                        route: setup.route.clone(),
                        live,
                    },
                )?;
                let (frames_tx, frames_rx) = bounded(if live { 4 } else { 16 });
                let (facts_tx, facts_rx) = bounded(4096);
                let spare = spare_tx.clone();
                let lossless = !live;
                let handle = std::thread::Builder::new()
                    .name("camal-rerun".into())
                    .spawn(move || run(sink, frames_rx, facts_rx, spare, lossless))
                    .map_err(|e| crate::error::Error::Rerun {
                        what: "cannot start the recording thread".into(),
                        source: Box::new(e),
                    })?;
                workers.push(Worker {
                    what: describe(t),
                    lossless,
                    frames: Some(frames_tx),
                    facts: Some(facts_tx),
                    last_picture: None,
                    pictured: vec![false; PICTURED],
                    handle: Some(handle),
                });
            }
            Ok(RerunRecordings {
                workers,
                shapes: setup.shapes.to_vec(),
                references: refs.len(),
                pooled: Vec::new(),
                spare: Some(spare_rx),
                grid: Vec::new(),
                frames: 0,
            })
        }
        #[cfg(not(feature = "rerun"))]
        {
            // A pipeline file that asks for a recording still runs on such a build.
            let _ = (reference, setup);
            eprintln!(
                "warning: no Rerun recording: this camal was built without the `rerun` feature (rebuild with default features)"
            );
            Ok(RerunRecordings::default())
        }
    }

    /// Whether anything is recorded.
    pub fn is_active(&self) -> bool {
        #[cfg(feature = "rerun")]
        return !self.workers.is_empty();
        #[cfg(not(feature = "rerun"))]
        false
    }

    /// A query frame as it leaves the pipeline: its picture and attention.
    pub fn query(&mut self, item: &QueryFrame<'_>) {
        #[cfg(feature = "rerun")]
        if !self.workers.is_empty() {
            self.frames += 1;
            let mut q = self
                .spare
                .as_ref()
                .and_then(|s| s.try_iter().find_map(|a| Arc::try_unwrap(a).ok()))
                .unwrap_or_default();
            self.fill(item, &mut q);
            let q = Arc::new(q);
            let now = std::time::Instant::now();
            let every = std::time::Duration::from_secs_f64(1.0 / LIVE_FPS);
            for w in &mut self.workers {
                let Some(tx) = &w.frames else { continue };
                let sent = if w.lossless {
                    tx.send(q.clone()).is_ok()
                } else if w.last_picture.is_some_and(|t| now.duration_since(t) < every) {
                    false
                } else {
                    let sent = !matches!(tx.try_send(q.clone()), Err(TrySendError::Full(_)));
                    if sent {
                        w.last_picture = Some(now);
                    }
                    sent
                };
                w.pictured[item.seq % PICTURED] = sent;
            }
        }
        let _ = item;
    }

    #[cfg(feature = "rerun")]
    fn fill(&mut self, item: &QueryFrame<'_>, q: &mut QueryView) {
        let f = item.frame;
        q.seq = item.seq;
        q.index = f.index;
        q.stamp_ns = f.stamp_ns;
        q.width = f.width;
        q.height = f.height;
        q.rgb.clear();
        q.rgb.extend_from_slice(&f.rgb);
        q.layers.resize_with(item.layers.len(), AttentionView::default);
        for ((l, s), v) in item.layers.iter().zip(&self.shapes).zip(&mut q.layers) {
            let max = super::attention::grid(l, *s, &mut self.grid).max(f32::MIN_POSITIVE);
            v.heat.clear();
            v.heat.extend(self.grid.iter().map(|g| g / max));
            let (sx, sy) = (f.width as f32 / s.w as f32, f.height as f32 / s.h as f32);
            v.boxes.clear();
            v.boxes.extend(l.regions.iter().take(super::rerun::BOXES).map(|r| {
                let [y0, x0, y1, x1] = r.bbox.map(f32::from);
                ([x0 * sx, y0 * sy, x1 * sx, y1 * sy], r.channel)
            }));
        }
    }

    /// A query's scores against every reference, as they are computed (the
    /// similarity matrix).
    pub fn scores(&mut self, seq: usize, row: &[f32]) {
        #[cfg(feature = "rerun")]
        if !self.workers.is_empty() {
            let cols = super::rerun::SimMatrix::columns_for(self.references);
            super::rerun::pool_row(row, cols, &mut self.pooled);
            self.send_pooled(seq);
        }
        let _ = (seq, row);
    }

    /// An index's candidates for a query (the similarity matrix, where known).
    pub fn candidates(&mut self, seq: usize, candidates: &[Candidate]) {
        #[cfg(feature = "rerun")]
        if !self.workers.is_empty() {
            let cols = super::rerun::SimMatrix::columns_for(self.references);
            super::rerun::pool_candidates(candidates, self.references, cols, &mut self.pooled);
            self.send_pooled(seq);
        }
        let _ = (seq, candidates);
    }

    #[cfg(feature = "rerun")]
    fn send_pooled(&mut self, seq: usize) {
        for w in &self.workers {
            if let Some(tx) = &w.facts {
                let _ = tx.send(Fact::Scores(seq, self.pooled.clone()));
            }
        }
    }

    /// A query's final answer and its stage times.
    pub fn matched(&mut self, m: &MatchView) {
        #[cfg(feature = "rerun")]
        for w in &self.workers {
            if let Some(tx) = &w.facts {
                let _ = tx.send(Fact::Match(Box::new(m.clone()), w.pictured[m.seq % PICTURED]));
            }
        }
        let _ = m;
    }

    /// The end-of-run views (`curves`: name, precision-recall curve, AUC); closes every
    /// recording and says when a live one was thinned.
    pub fn finish(self, curves: &[(&str, &PrCurve, f64)], summary_markdown: &str) -> Result<()> {
        #[cfg(feature = "rerun")]
        {
            let mut first_err = None;
            let mut workers = self.workers;
            for w in &mut workers {
                if let Some(tx) = &w.facts {
                    let _ = tx.send(Fact::Finish(Box::new(Ending {
                        curves: curves.iter().map(|(n, c, a)| (n.to_string(), (*c).clone(), *a)).collect(),
                        summary: summary_markdown.to_string(),
                    })));
                }
                match w.close() {
                    Some(Ok(thinned)) if thinned > 0 => eprintln!(
                        "note: Rerun ({}): {thinned} of {} frames were sent without their pictures, to keep up with the pipeline (at most {LIVE_FPS} a second live); scores, matches, failures and timing are complete",
                        w.what, self.frames
                    ),
                    Some(Err(e)) => {
                        first_err.get_or_insert(e);
                    }
                    _ => {}
                }
            }
            if let Some(e) = first_err {
                return Err(e);
            }
        }
        let _ = (curves, summary_markdown);
        Ok(())
    }
}
