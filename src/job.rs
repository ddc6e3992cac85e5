//! The job: a resolved pipeline with its model and encoder, the files it reads, its
//! output directory (locked while it writes), and the codebook, projection and
//! reference database it trains, caches and reuses. Every command of the CLI and the
//! Python bindings start from a [`Job`]; [`crate::map`] writes and opens its map files,
//! [`crate::matching`] runs its query traverse against them.

use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};
use std::time::Instant;

use half::slice::HalfFloatSliceExt;
use indicatif::{ProgressBar, ProgressStyle};
use rand::seq::index::sample;
use rand::SeedableRng;
use sha2::{Digest, Sha256};

use crate::cnn::Model;
use crate::config::PipelineSettings;
use crate::database::Database;
use crate::encoder::EncoderNetwork;
use crate::error::{Error, Result};
use crate::files::{names, DirLock, Inputs};
use crate::overrides::Overrides;
use crate::pipeline::{self, EncodePass, EncodedFrame, Event, Product};
use crate::projection::{Projected, Projection};
use crate::source::{self, FrameSource};
use crate::timing::Times;
use crate::vlad::{Codebook, KMeans};

/// A progress bar on stderr; hidden when stderr is not a terminal.
pub fn progress(len: usize, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len as u64);
    if let Ok(style) = ProgressStyle::with_template("{msg:>10} [{bar:30}] {pos}/{len} {rate} eta {eta}") {
        let style = style
            .with_key("rate", |s: &indicatif::ProgressState, w: &mut dyn std::fmt::Write| {
                let _ = write!(w, "{:.1}/s", s.per_sec());
            })
            .progress_chars("=> ");
        pb.set_style(style);
    }
    pb.set_message(what.to_string());
    pb
}

/// The identities of the codebook and projection a map was built with, and the
/// directories their files may be cached in.
#[derive(Debug, Clone)]
struct MapTrained {
    map: PathBuf,
    codebook: String,
    projection: String,
    dirs: Vec<PathBuf>,
    /// Refuse, instead of training, when they are not found (an append: a codebook
    /// trained on the new drive is never the map's).
    required: bool,
}

impl MapTrained {
    /// The first readable file named `name` in the map's directories that `ok` accepts.
    fn find<T>(&self, name: &str, load: impl Fn(&Path) -> Result<T>, ok: impl Fn(&T) -> bool) -> Option<T> {
        self.dirs.iter().filter_map(|d| load(&d.join(name)).ok()).find(|t| ok(t))
    }

    fn missing(&self, what: &str, identity: &str, name: &str) -> Error {
        Error::Input {
            path: self.map.clone(),
            reason: format!(
                "the map was built with the {what} {identity}, and no {name} with that identity is beside it or in \
                 the output directory ({}): name the {what} file in the pipeline, or use the output directory the \
                 map was built in (-o)",
                self.dirs.iter().map(|d| d.display().to_string()).collect::<Vec<_>>().join(", ")
            ),
        }
    }
}

/// Refuses a directory that cannot be written, before the long work that would write
/// into it (`what` names it in the error).
pub fn writable(dir: &Path, what: &str) -> Result<()> {
    let probe = dir.join(format!(".camal-write-check-{}", std::process::id()));
    std::fs::write(&probe, b"")
        .map_err(|e| Error::Output { path: dir.to_path_buf(), reason: format!("{what} is not writable: {e}") })?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}

/// Whether two directories are different ones (by identity, links resolved).
fn identity_differs(a: &Path, b: &Path) -> bool {
    match (std::fs::canonicalize(a), std::fs::canonicalize(b)) {
        (Ok(a), Ok(b)) => a != b,
        _ => a != b,
    }
}

/// What the commands share.
pub struct Job {
    pub pipeline: PipelineSettings,
    pub model: Model,
    pub spec: Arc<EncoderNetwork>,
    /// Every file the run reads: no output may be one of them.
    pub inputs: Inputs,
    /// The codebook and projection of the map this job matches against or appends to
    /// ([`Job::adopt_map`]): found by identity instead of trained.
    map_trained: Option<MapTrained>,
    lock: OnceLock<DirLock>,
}

impl Job {
    /// Loads a pipeline file with overrides, its model, and builds the encoder.
    pub fn open(path: &Path, ov: &Overrides) -> Result<Job> {
        let mut pipeline = PipelineSettings::load(path)?;
        ov.apply(&mut pipeline)?;
        let model = Model::open(&pipeline.model, &pipeline.base)?;
        let spec = EncoderNetwork::new(&model, &pipeline.layers, pipeline.n, pipeline.input_size)?;
        let mut inputs = Inputs::default();
        inputs.add(path);
        for p in [&pipeline.reference, &pipeline.query, &pipeline.codebook, &pipeline.projection].into_iter().flatten()
        {
            inputs.add(p);
        }
        if let Some(crate::config::GroundTruthSpec::File(p)) = &pipeline.ground_truth {
            inputs.add(p);
        }
        for side in pipeline.poses.iter().flat_map(|p| [&p.reference, &p.query]) {
            if let crate::positions::PoseInput::Csv(p) = side {
                inputs.add(p);
            }
        }
        for p in model.files() {
            inputs.add(&p);
        }
        Ok(Job { pipeline, model, spec: Arc::new(spec), inputs, map_trained: None, lock: OnceLock::new() })
    }

    /// The reference traverse, or an error saying how to name one.
    pub fn reference(&self) -> Result<Box<dyn FrameSource>> {
        let p = self.pipeline.reference.as_ref().ok_or_else(|| Error::Config {
            path: self.pipeline.source.clone(),
            reason: "no reference traverse: set [input] reference or pass --reference".into(),
        })?;
        source::open(p, &self.pipeline.selection)
    }

    /// The query traverse, or an error saying how to name one.
    pub fn query(&self) -> Result<Box<dyn FrameSource>> {
        let p = self.query_path()?;
        source::open(p, &self.pipeline.selection)
    }

    /// The query traverse's path.
    pub fn query_path(&self) -> Result<&Path> {
        self.pipeline.query.as_deref().ok_or_else(|| Error::Config {
            path: self.pipeline.source.clone(),
            reason: "no query traverse: set [input] query or pass --query".into(),
        })
    }

    /// Runs the pipeline over a source, skipping undecodable frames (with a warning)
    /// when the pipeline says so. Returns the pass's stats and skipped-frame count.
    pub fn stream(
        &self,
        src: &dyn FrameSource,
        keep: &(dyn Fn(usize) -> bool + Sync),
        product: Product,
        what: &str,
        mut sink: impl FnMut(&EncodedFrame) -> Result<()>,
    ) -> (Result<pipeline::Stats>, usize) {
        let pb = progress(src.len_hint().unwrap_or(0), what);
        let mut skipped = 0;
        let pass = EncodePass { source: src, keep, spec: self.spec.clone(), product };
        let res = pipeline::run(
            pass,
            &self.pipeline.runtime,
            |item| {
                if let Some(w) = &item.frame.warning {
                    pb.suspend(|| eprintln!("warning: {w}"));
                }
                sink(item)
            },
            &mut |event| match event {
                Event::Delivered => pb.inc(1),
                Event::Skipped(e) => {
                    skipped += 1;
                    pb.suspend(|| eprintln!("warning: skipped frame: {e}"));
                }
            },
        );
        pb.finish_and_clear();
        (res, skipped)
    }

    /// The reference traverse whose positions `[poses]` reads, or an error saying how
    /// to name one.
    pub fn pose_reference(&self) -> Result<&Path> {
        self.pipeline.reference.as_deref().ok_or_else(|| Error::Config {
            path: self.pipeline.source.clone(),
            reason: "[poses] needs the reference traverse whose positions it reads: set [input] reference or pass \
                     --reference"
                .into(),
        })
    }

    /// What can be checked before the long work (codebook training, encoding): the
    /// output directory is writable, the ground truth reads, the traverses exist.
    pub fn preflight(&self, needs_query: bool) -> Result<()> {
        let out = self.output_dir()?;
        writable(&out, "the output directory")?;
        if let Some(ix) = &self.pipeline.index {
            let dims = self.pipeline.dims.unwrap_or(self.pipeline.vlad.words * self.spec.dim);
            if ix.pq_bytes == 0 || dims % ix.pq_bytes != 0 {
                return Err(Error::Config {
                    path: self.pipeline.source.clone(),
                    reason: format!(
                        "[index] pq_bytes = {} does not divide the descriptor's {dims} dimensions (each code byte \
                         covers dims / pq_bytes of them): choose a divisor of {dims}",
                        ix.pq_bytes
                    ),
                });
            }
        }
        if needs_query {
            for t in &self.pipeline.rerun {
                if let crate::sink::RerunTarget::Save(p) = t {
                    self.check_named_output(p, &[crate::map::default_database(&out)])?;
                }
            }
        }
        if let Some(g) = self.pipeline.ground_truth.as_ref().filter(|_| needs_query) {
            g.load()?;
        }
        if let Some(p) = self.pipeline.poses.as_ref().filter(|_| needs_query) {
            // Read once here so that a missing topic or a bad CSV stops the run before
            // the long work; the run reads them again (they are small).
            let stamp = self.pipeline.selection.stamp;
            crate::positions::read_pair(p, self.pose_reference()?, self.query_path()?, stamp)?;
        }
        if let Some(odo) = self.pipeline.sequence.as_ref().and_then(|s| s.odometry.as_ref()).filter(|_| needs_query) {
            if self.pipeline.poses.is_none() {
                return Err(Error::Config {
                    path: self.pipeline.source.clone(),
                    reason: "[sequence] odometry needs the reference's positions, for how far apart its places are: \
                             add [poses] (or --poses)"
                        .into(),
                });
            }
            let max_gap = self.pipeline.poses.as_ref().map_or(crate::positions::MAX_GAP_S, |s| s.max_gap_s);
            let input = crate::positions::PoseInput::parse(odo);
            crate::positions::Odometry::read(&input, self.query_path()?, self.pipeline.selection.stamp, max_gap)?;
        }
        let check = |p: &Path, what: &str| match std::fs::metadata(p) {
            Err(_) => {
                Err(Error::Input { path: p.to_path_buf(), reason: format!("the {what} traverse does not exist") })
            }
            Ok(m) if !m.is_dir() && !m.is_file() => Err(Error::Input {
                path: p.to_path_buf(),
                reason: format!(
                    "the {what} traverse is neither a folder of images nor an MCAP log file (a FIFO, socket or device?)"
                ),
            }),
            Ok(_) => Ok(()),
        };
        if let Some(r) = &self.pipeline.reference {
            check(r, "reference")?;
        }
        if needs_query {
            check(self.query_path()?, "query")?;
        }
        Ok(())
    }

    /// The same job writing to `dir` (its lock taken when first written to). What was
    /// read from the old output directory (a codebook, a projection) stays read.
    pub fn with_output(mut self, dir: PathBuf) -> Job {
        self.pipeline.output = dir;
        self.lock = OnceLock::new();
        self
    }

    /// Creates the output directory and takes its lock (held while the job lives).
    pub fn output_dir(&self) -> Result<PathBuf> {
        let d = &self.pipeline.output;
        if self.lock.get().is_none() {
            if d.exists() && !d.is_dir() {
                return Err(Error::Output {
                    path: d.clone(),
                    reason: "it is a file, not a directory: the output directory (-o) is where the outputs go, \
                             created if missing"
                        .into(),
                });
            }
            if self.inputs.is_input_folder(d) {
                return Err(Error::Output {
                    path: d.clone(),
                    reason: "it is (or links to) an input folder of this run: camal never writes into its inputs; \
                             choose another output directory (-o)"
                        .into(),
                });
            }
            std::fs::create_dir_all(d).map_err(|e| Error::io(d, e))?;
            let lock = DirLock::take(d)?;
            let _ = self.lock.set(lock);
        }
        Ok(d.clone())
    }

    /// The path of an output file in the output directory, refused when it is one of
    /// the run's inputs.
    pub fn output_file(&self, name: &str) -> Result<PathBuf> {
        let p = self.output_dir()?.join(name);
        self.inputs.check(&p)?;
        Ok(p)
    }

    /// The key of a codebook trained on `images` with these settings.
    fn training_key(&self, images: &dyn FrameSource) -> String {
        let v = &self.pipeline.vlad;
        let settings = self.spec.settings(v.words, "");
        let key = format!(
            "{}|{}|seed {}|iterations {}|frames {}|rows {}",
            settings.json(),
            images.fingerprint(),
            v.seed,
            v.iterations,
            v.train_frames,
            v.train_rows
        );
        format!("sha256:{:x}", Sha256::digest(key.as_bytes()))
    }

    /// Trains a codebook on the regional features of (up to `train_frames` evenly
    /// spaced) images of `images`.
    pub fn train_codebook(&self, images: &dyn FrameSource) -> Result<Codebook> {
        let v = &self.pipeline.vlad;
        let n = images.len_hint().unwrap_or(v.train_frames).max(1);
        let step = n.div_ceil(v.train_frames.max(1)).max(1);
        let dim = self.spec.dim;
        let mut rows: Vec<f32> = Vec::new();
        let mut used = 0usize;
        let (res, _) = self.stream(images, &|i| i % step == 0, Product::Rows, "features", |item| {
            // Zero rows are padding for layers with fewer than N regions: they carry no
            // appearance and would only pull a word to the origin.
            for r in item.rows.chunks(dim) {
                if r.iter().any(|&x| x != 0.0) {
                    rows.extend_from_slice(r);
                }
            }
            used += 1;
            // Keep the training set bounded whatever the log length: thin it by half
            // (deterministically) whenever it holds twice the rows k-means will use.
            if rows.len() / dim > 2 * v.train_rows.max(1) {
                let kept: Vec<f32> = rows.chunks(dim).step_by(2).flatten().copied().collect();
                rows = kept;
            }
            Ok(())
        });
        match res {
            Ok(_) | Err(Error::Damaged { .. }) if used > 0 => {}
            // Nothing is written before the codebook exists: say so.
            Err(Error::Interrupted { .. }) => {
                return Err(Error::InterruptedBefore { doing: "extracting the codebook's training features" })
            }
            Ok(_) => {
                return Err(Error::Input {
                    path: images.describe().into(),
                    reason: "no frames to train a codebook on".into(),
                })
            }
            Err(e) => return Err(e),
        }
        let count = rows.len() / dim;
        if count > v.train_rows {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(v.seed);
            let mut keep = sample(&mut rng, count, v.train_rows).into_vec();
            keep.sort_unstable();
            let mut sub = Vec::with_capacity(v.train_rows * dim);
            for i in keep {
                sub.extend_from_slice(&rows[i * dim..(i + 1) * dim]);
            }
            rows = sub;
        }
        let km = KMeans { words: v.words, max_iterations: v.iterations, seed: v.seed, ..KMeans::default() };
        let t = Instant::now();
        let pb = progress(v.iterations, "k-means");
        let interrupt = self.pipeline.runtime.interrupt;
        let trained = km.train_with_progress(&rows, dim, self.training_key(images), &mut |it| {
            pb.set_position(it as u64);
            !interrupt.load(std::sync::atomic::Ordering::Relaxed)
        });
        pb.finish_and_clear();
        let (cb, rep) = trained?;
        eprintln!(
            "codebook: {} words from {} regional features of {} frames, {} k-means iterations{} in {:.1} s",
            v.words,
            rows.len() / dim,
            used,
            rep.iterations,
            if rep.converged { " (converged)" } else { "" },
            t.elapsed().as_secs_f64()
        );
        Ok(cb)
    }

    /// The pipeline's codebook: the named file, or one trained on the reference
    /// traverse and cached in the output directory (reused while inputs and settings
    /// are unchanged).
    pub fn codebook(&self) -> Result<Codebook> {
        let adopted = match (&self.pipeline.codebook, &self.map_trained) {
            (None, Some(m)) if !m.codebook.is_empty() => {
                match m.find(names::CODEBOOK, Codebook::load, |cb| cb.identity == m.codebook) {
                    None if m.required => return Err(m.missing("codebook", &m.codebook, names::CODEBOOK)),
                    found => found,
                }
            }
            _ => None,
        };
        let cb = match (&self.pipeline.codebook, adopted) {
            (_, Some(cb)) => cb,
            (Some(path), None) => Codebook::load(path)?,
            // Trained on (or cached from) the pipeline's reference, as for a new map; a
            // match refuses the map if this is not its codebook.
            (None, None) => {
                let reference = self.reference()?;
                let key = self.training_key(&*reference);
                // A valid cache is read without the output directory's lock: jobs that
                // only encode (Python encoders, Ray actors) share it. Caches are
                // written atomically, so a reader never sees half of one.
                match Codebook::load(&self.pipeline.output.join(names::CODEBOOK)) {
                    Ok(cb) if cb.identity == key => cb,
                    _ => {
                        let cache = self.output_file(names::CODEBOOK)?;
                        let cb = self.train_codebook(&*reference)?;
                        cb.save(&cache)?;
                        cb
                    }
                }
            }
        };
        let path = self.pipeline.codebook.clone().unwrap_or_else(|| PathBuf::from("codebook"));
        if cb.dim != self.spec.dim {
            return Err(Error::Codebook {
                path,
                reason: format!(
                    "its words have {} dimensions but the pipeline's layers have {} channels",
                    cb.dim, self.spec.dim
                ),
            });
        }
        if cb.words != self.pipeline.vlad.words {
            return Err(Error::Codebook {
                path,
                reason: format!("it has {} words but the pipeline asks for {}", cb.words, self.pipeline.vlad.words),
            });
        }
        Ok(cb)
    }

    /// The `camal` metadata record of an output log: settings and identities.
    pub fn metadata(&self, cb: &Codebook, db: &Database) -> std::collections::BTreeMap<String, String> {
        let mut m = std::collections::BTreeMap::new();
        m.insert("camal_version".into(), env!("CARGO_PKG_VERSION").into());
        m.insert("pipeline_file".into(), self.pipeline.source.display().to_string());
        m.insert("settings".into(), self.spec.settings(cb.words, &cb.identity).json());
        m.insert("model".into(), format!("{} ({})", self.model.spec.name, self.model.source));
        m.insert("model_identity".into(), self.model.identity.clone());
        m.insert("codebook_identity".into(), cb.identity.clone());
        m.insert("database_identity".into(), db.identity.clone());
        m.insert("database_source".into(), db.source.clone());
        m.insert("references".into(), db.len().to_string());
        if let Some(q) = &self.pipeline.query {
            m.insert("query".into(), q.display().to_string());
        }
        m
    }

    /// The identity a database built with `cb` (and `projection`) carries.
    pub fn database_identity(&self, cb: &Codebook, projection: Option<&Projection>) -> String {
        let base = self.spec.settings(cb.words, &cb.identity).identity();
        match projection {
            None => base,
            Some(p) => format!("{base}+projection:{}:{}", p.dims(), p.identity),
        }
    }

    /// The settings a database records for people reading it.
    pub fn database_settings(&self, cb: &Codebook, projection: Option<&Projection>) -> String {
        let json = self.spec.settings(cb.words, &cb.identity).json();
        match projection {
            None => json,
            Some(p) => format!("{json} + projection pca-whiten to {} dims ({})", p.dims(), p.identity),
        }
    }

    /// The key of a projection trained on `images` with `cb` and these settings.
    fn projection_key(&self, cb: &Codebook, images: &dyn FrameSource, dims: usize) -> String {
        let key = format!(
            "{}|{}|dims {dims}|frames {}|whitening {}",
            self.spec.settings(cb.words, &cb.identity).json(),
            images.fingerprint(),
            self.pipeline.projection_frames,
            self.pipeline.whitening
        );
        format!("sha256:{:x}", Sha256::digest(key.as_bytes()))
    }

    /// Learns the projection on the full descriptors of (up to `[descriptor]
    /// train_frames` evenly spaced) frames of `images`.
    pub fn train_projection(&self, cb: &Arc<Codebook>, images: &dyn FrameSource, dims: usize) -> Result<Projection> {
        let frames = self.pipeline.projection_frames;
        let n = images.len_hint().unwrap_or(frames).max(1);
        let input = cb.descriptor_len();
        let mut kept: Vec<half::f16> = Vec::new();
        let pick = |i: usize| evenly_spaced(i, n, frames);
        let (res, _) = self.stream(images, &pick, Product::Descriptor(cb.clone()), "projection", |item| {
            if kept.len() / input < frames {
                let at = kept.len();
                kept.resize(at + input, half::f16::ZERO);
                kept[at..].convert_from_f32_slice(&item.descriptor);
            }
            Ok(())
        });
        match res {
            Ok(_) | Err(Error::Damaged { .. }) => {}
            Err(Error::Interrupted { .. }) => {
                return Err(Error::InterruptedBefore { doing: "encoding the projection's training frames" })
            }
            Err(e) => return Err(e),
        }
        let t = Instant::now();
        let mut p = Projection::learn_with(&kept, input, dims, self.pipeline.whitening)?;
        p.trained_on = self.projection_key(cb, images, dims);
        p.codebook = cb.identity.clone();
        eprintln!(
            "projection: {input} -> {} dimensions (PCA, whitened) from {} frames in {:.1} s",
            p.dims(),
            kept.len() / input,
            t.elapsed().as_secs_f64()
        );
        if p.dims() < dims {
            eprintln!(
                "warning: {} reference frames give at most {} dimensions, not the {dims} asked for",
                kept.len() / input,
                p.dims()
            );
        }
        Ok(p)
    }

    /// The codebook and the projection (when the pipeline has one), as
    /// [`Job::codebook`] and [`Job::projection`] give them.
    pub fn trained(&self) -> Result<(Arc<Codebook>, Option<Arc<Projection>>)> {
        let cb = Arc::new(self.codebook()?);
        let projection = self.projection(&cb)?;
        Ok((cb, projection))
    }

    /// The pipeline's projection (None: full descriptors): the named file, or one
    /// trained on the reference traverse and cached in the output directory.
    pub fn projection(&self, cb: &Arc<Codebook>) -> Result<Option<Arc<Projection>>> {
        let Some(dims) = self.pipeline.dims else { return Ok(None) };
        let adopted = match (&self.pipeline.projection, &self.map_trained) {
            (None, Some(m)) if !m.projection.is_empty() => {
                match m.find(names::PROJECTION, Projection::load, |p| p.identity == m.projection) {
                    None if m.required => return Err(m.missing("projection", &m.projection, names::PROJECTION)),
                    found => found,
                }
            }
            _ => None,
        };
        let p = match (&self.pipeline.projection, adopted) {
            (_, Some(p)) => p,
            (Some(path), None) => {
                let p = Projection::load(path)?;
                let refuse = |reason: String| Error::Projection { path: path.clone(), reason };
                if p.input() != cb.descriptor_len() {
                    return Err(refuse(format!(
                        "it takes descriptors of {} floats but the pipeline makes {}",
                        p.input(),
                        cb.descriptor_len()
                    )));
                }
                if p.dims() != dims {
                    return Err(refuse(format!(
                        "it projects to {} dimensions but the pipeline's [descriptor] dims is {dims}: set dims = {} \
                         or learn a projection to {dims} (`camal vocab --projection`)",
                        p.dims(),
                        p.dims()
                    )));
                }
                if p.codebook.is_empty() {
                    eprintln!(
                        "warning: {} does not record the codebook it was learned with; it is used as if it were \
                         this pipeline's ({})",
                        path.display(),
                        cb.identity
                    );
                } else if p.codebook != cb.identity {
                    return Err(refuse(format!(
                        "it was learned on the descriptors of another codebook ({}) than the pipeline's ({}): \
                         learn it again with this codebook (`camal vocab --codebook FILE --projection FILE`)",
                        p.codebook, cb.identity
                    )));
                }
                p
            }
            (None, None) => {
                let reference = self.reference()?;
                let key = self.projection_key(cb, &*reference, dims);
                // Read without the lock when valid, as the codebook is.
                match Projection::load(&self.pipeline.output.join(names::PROJECTION)) {
                    Ok(p) if p.trained_on == key => p,
                    _ => {
                        let cache = self.output_file(names::PROJECTION)?;
                        let p = self.train_projection(cb, &*reference, dims)?;
                        p.save(&cache)?;
                        p
                    }
                }
            }
        };
        Ok(Some(Arc::new(p)))
    }

    /// An empty database of this pipeline's descriptors (its identity: model, layers,
    /// codebook, projection), which `camal match` accepts as its map.
    pub fn new_database(&self, cb: &Codebook, projection: Option<&Projection>) -> Database {
        let dim = projection.map_or(cb.descriptor_len(), Projection::dims);
        let mut db = Database::new(dim, self.database_identity(cb, projection), self.database_settings(cb, projection));
        db.codebook = cb.identity.clone();
        db.projection = projection.map(|p| p.identity.clone()).unwrap_or_default();
        db
    }

    /// Uses the codebook and projection the map at `path` was built with (which its
    /// database records), found by identity beside it or in the output directory,
    /// instead of training them on the pipeline's reference: matching against a map
    /// and appending to it need the map's, whatever the pipeline's `[input]` says.
    /// Maps written before databases recorded them keep the old way.
    /// `required`: refuse when they are not found (an append), instead of training
    /// them as for a new map (a match, which then refuses a map they do not fit).
    pub fn adopt_map(&mut self, path: &Path, db: &Database, required: bool) {
        if db.codebook.is_empty() {
            return;
        }
        let mut dirs = vec![self.pipeline.output.clone()];
        if let Some(d) = path.parent().map(|d| if d.as_os_str().is_empty() { Path::new(".") } else { d }) {
            if identity_differs(d, &self.pipeline.output) {
                dirs.push(d.to_path_buf());
            }
        }
        self.map_trained = Some(MapTrained {
            map: path.to_path_buf(),
            codebook: db.codebook.clone(),
            projection: db.projection.clone(),
            dirs,
            required,
        });
    }

    /// Refuses a file named on the command line as an output (`--database`,
    /// `--rerun-save`, `--codebook`) when it is one of the files this job reads: its
    /// inputs, the codebook and projection cached in the output directory, and the map
    /// files `map` (databases, with their indexes).
    pub fn check_named_output(&self, path: &Path, map: &[PathBuf]) -> Result<()> {
        self.inputs.check(path)?;
        let mut files = vec![self.pipeline.output.join(names::CODEBOOK), self.pipeline.output.join(names::PROJECTION)];
        for p in map {
            files.push(p.clone());
            files.push(crate::map::index_path(p));
        }
        let mut own = Inputs::default();
        for f in &files {
            own.add(f);
        }
        own.check(path)?;
        // A cache not written yet (a first run) is refused by where it will be.
        match files.iter().find(|f| crate::files::same_place(f, path)) {
            Some(f) => Err(Error::Output {
                path: path.to_path_buf(),
                reason: format!("refusing to write over {}, which this run reads or writes itself", f.display()),
            }),
            None => Ok(()),
        }
    }

    /// Encodes the reference traverse into a database. A damaged reference log is an
    /// error: a database must not silently miss part of the route.
    pub fn build_database(
        &self,
        cb: &Arc<Codebook>,
        projection: Option<&Arc<Projection>>,
    ) -> Result<(Database, Times)> {
        let reference = self.reference()?;
        let proj = projection.map(|p| &**p);
        let mut db = self.new_database(cb, proj);
        db.source = reference.fingerprint();
        let input = self.pipeline.reference.as_ref().map(|p| p.display().to_string()).unwrap_or_default();
        db.drives = vec![crate::database::Drive { first_row: 0, source: input }];
        let mut times = Times::default();
        let mut block = Projected::new(projection.cloned());
        let mut add = |d: &[f32], (i, t, name): (i64, i64, String)| -> Result<()> {
            db.push(d, i, t, &name);
            Ok(())
        };
        let (res, _) = self.stream(&*reference, &|_| true, Product::Descriptor(cb.clone()), "reference", |item| {
            times.push(&item.times);
            let f = &item.frame;
            Database::check_descriptor(&item.descriptor).map_err(|why| Error::Input {
                path: reference.describe().into(),
                reason: format!("frame {} ({}) encodes to an unusable descriptor: {why}", f.index, f.name),
            })?;
            block.push(&item.descriptor, (f.index as i64, f.stamp_ns, f.name.clone()), &mut add)
        });
        block.flush(&mut add)?;
        times.wall_s = match res {
            Err(Error::Interrupted { .. }) => {
                return Err(Error::InterruptedBefore { doing: "encoding the reference database" })
            }
            Err(Error::Damaged { path, frames, reason }) => {
                return Err(Error::DamagedReference { path, frames, reason })
            }
            r => r?.wall_s,
        };
        let damage = reference.damage();
        if !damage.is_empty() {
            return Err(Error::DamagedReference {
                path: reference.describe().into(),
                frames: db.len(),
                reason: damage.join("; "),
            });
        }
        if db.is_empty() {
            return Err(Error::Input { path: reference.describe().into(), reason: "no reference frames".into() });
        }
        Ok((db, times))
    }

    /// The cached database in `path` if it was built from the same reference with the
    /// same settings, else a freshly built (and saved) one.
    pub fn database(&self, cb: &Arc<Codebook>, projection: Option<&Arc<Projection>>, path: &Path) -> Result<Database> {
        let reference = self.reference()?;
        if let Ok(db) = Database::load(path) {
            if db.identity == self.database_identity(cb, projection.map(|p| &**p))
                && db.source == reference.fingerprint()
            {
                eprintln!("database: reusing {} ({} references)", path.display(), db.len());
                return Ok(db);
            }
            if crate::map::is_appended(&db) {
                return Err(Error::Usage(format!(
                    "{} is a map of several drives (grown by `camal index --append`), not a cache of this \
                     reference: `camal run` would replace it. Match against it with `camal match`, or give \
                     `camal run` another output directory (-o)",
                    path.display()
                )));
            }
        }
        let (db, times) = self.build_database(cb, projection)?;
        db.save(path)?;
        eprintln!("database: {} references encoded in {:.1} s, saved to {}", db.len(), times.wall_s, path.display());
        Ok(db)
    }
}

/// Whether frame `i` of `n` is one of `frames` evenly spaced ones (every frame when
/// `n <= frames`): frame `i` is kept when `i * frames / n` steps up, so exactly
/// `min(n, frames)` frames are kept, at most one apart more than the others. (A stride of
/// `ceil(n / frames)` kept 1,289 of 2,577 frames for 2,048 asked: the projection learned
/// from half the reference it was meant to.)
pub(crate) fn evenly_spaced(i: usize, n: usize, frames: usize) -> bool {
    if n <= frames {
        return true;
    }
    i < n && (i * frames).div_ceil(n) != ((i + 1) * frames).div_ceil(n)
}

#[cfg(test)]
mod tests {
    use super::evenly_spaced;

    #[test]
    fn the_projection_learns_from_as_many_frames_as_asked_evenly_spaced() {
        for (n, frames) in [(2577, 2048), (999, 400), (999, 998), (5, 2), (10, 10), (7, 100), (1_000_000, 2048)] {
            let kept: Vec<usize> = (0..n).filter(|&i| evenly_spaced(i, n, frames)).collect();
            assert_eq!(kept.len(), frames.min(n), "{n} frames, {frames} asked");
            assert_eq!(kept[0], 0);
            let gaps: Vec<usize> = kept.windows(2).map(|w| w[1] - w[0]).collect();
            let (lo, hi) = (gaps.iter().min().copied().unwrap_or(1), gaps.iter().max().copied().unwrap_or(1));
            assert!(hi - lo <= 1, "{n} frames, {frames} asked: gaps {lo}..{hi}");
        }
    }
}
