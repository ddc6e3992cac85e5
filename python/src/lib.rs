//! camal from Python: the library's stages (pipeline files, the encoder, image message
//! decoding, databases and search, the metrics), not the CLI. Every call that computes
//! releases the GIL; errors are `camal.CamalError` with the CLI's messages.

use std::path::PathBuf;
use std::sync::Arc;

use numpy::ndarray::{Array2, ArrayView3};
use numpy::{IntoPyArray, PyArray2, PyArray3, PyReadonlyArray2, PyReadonlyArray4};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use camal::commands::Job;
use camal::config::Overrides;
use camal::database::{Database as Db, Storage};
use camal::encoder::Encoder as StageEncoder;
use camal::eval::{evaluate as eval_metrics, GroundTruth};
use camal::projection::Projection;
use camal::source::messages::{classify, decode};
use camal::source::{Frame, StampSource};
use camal::timing::FrameTimes;
use camal::vlad::Codebook;

pyo3::create_exception!(
    _camal,
    CamalError,
    pyo3::exceptions::PyException,
    "An error of camal, with the CLI's message."
);

fn err(e: camal::Error) -> PyErr {
    CamalError::new_err(e.to_string())
}

/// The pipeline-file overrides the CLI takes, as keyword arguments.
fn overrides(kw: Option<&Bound<'_, PyDict>>) -> PyResult<Overrides> {
    let mut ov = Overrides::default();
    let Some(kw) = kw else { return Ok(ov) };
    for (k, v) in kw.iter() {
        let key: String = k.extract()?;
        match key.as_str() {
            "reference" => ov.reference = Some(v.extract::<PathBuf>()?),
            "query" => ov.query = Some(v.extract::<PathBuf>()?),
            "ground_truth" => ov.ground_truth = Some(v.extract::<PathBuf>()?),
            "tolerance" => ov.tolerance = Some(v.extract()?),
            "output" => ov.output = Some(v.extract::<PathBuf>()?),
            "model" => ov.model = Some(v.extract()?),
            "topics" => ov.topics = v.extract()?,
            "start" => ov.start = Some(v.extract()?),
            "end" => ov.end = Some(v.extract()?),
            "every" => ov.every = Some(v.extract()?),
            "stamp" => {
                ov.stamp = Some(match v.extract::<String>()?.as_str() {
                    "log-time" | "log_time" => StampSource::LogTime,
                    "header" => StampSource::Header,
                    s => return Err(PyValueError::new_err(format!("stamp must be \"log-time\" or \"header\", not {s:?}"))),
                })
            }
            "no_sequence" => ov.no_sequence = v.extract()?,
            "lag" => ov.lag = Some(v.extract()?),
            other => {
                return Err(PyTypeError::new_err(format!(
                    "unknown override {other:?} (reference, query, ground_truth, tolerance, output, model, topics, start, end, every, stamp, no_sequence, lag)"
                )))
            }
        }
    }
    // A library call never records to Rerun.
    ov.no_rerun = true;
    Ok(ov)
}

/// A pipeline file, resolved with overrides, with its model loaded.
#[pyclass(module = "camal", frozen)]
struct Pipeline {
    job: Arc<Job>,
}

#[pymethods]
impl Pipeline {
    /// Loads a pipeline file; keyword arguments override it as the CLI's options do
    /// (reference, query, ground_truth, tolerance, output, model, topics, start, end,
    /// every, stamp, no_sequence, lag).
    #[staticmethod]
    #[pyo3(signature = (path, **overrides_))]
    fn load(py: Python<'_>, path: PathBuf, overrides_: Option<&Bound<'_, PyDict>>) -> PyResult<Pipeline> {
        let ov = overrides(overrides_)?;
        let job = py.allow_threads(|| Job::open(&path, &ov)).map_err(err)?;
        Ok(Pipeline { job: Arc::new(job) })
    }

    /// The encoder of this pipeline: its codebook (the named file, or trained on the
    /// reference traverse and cached in the output directory, as the CLI does) and its
    /// projection, when the pipeline has one. `threads`: the CNN's (default: all cores).
    #[pyo3(signature = (threads=None))]
    fn encoder(&self, py: Python<'_>, threads: Option<usize>) -> PyResult<Encoder> {
        let job = self.job.clone();
        let (codebook, projection) = py
            .allow_threads(|| -> camal::Result<_> {
                let cb = Arc::new(job.codebook()?);
                let projection = job.projection(&cb)?;
                Ok((cb, projection))
            })
            .map_err(err)?;
        let mut stages = StageEncoder::new(job.spec.clone());
        if let Some(t) = threads {
            stages.set_threads(t);
        }
        Ok(Encoder {
            inner: std::sync::Mutex::new(EncoderState {
                stages,
                codebook,
                projection,
                vlad: Vec::new(),
                out: Vec::new(),
                scratch: Vec::new(),
            }),
        })
    }

    /// The pipeline file's path.
    #[getter]
    fn path(&self) -> PathBuf {
        self.job.pipeline.source.clone()
    }

    /// The region layers' names.
    #[getter]
    fn layers(&self) -> Vec<String> {
        self.job.spec.layers.iter().map(|l| l.name.clone()).collect()
    }

    /// The model's name.
    #[getter]
    fn model(&self) -> String {
        self.job.model.spec.name.clone()
    }

    fn __repr__(&self) -> String {
        format!("camal.Pipeline({:?}, model={:?})", self.job.pipeline.source, self.job.model.spec.name)
    }
}

struct EncoderState {
    stages: StageEncoder,
    codebook: Arc<Codebook>,
    projection: Option<Arc<Projection>>,
    vlad: Vec<f32>,
    out: Vec<f32>,
    scratch: Vec<f32>,
}

impl EncoderState {
    fn dim(&self) -> usize {
        self.projection.as_ref().map_or(self.codebook.descriptor_len(), |p| p.dims())
    }

    /// Encodes frames (RGB8, `h x w x 3` each) into `self.out`, one descriptor a row.
    fn encode(&mut self, frames: &[(Vec<u8>, usize, usize)]) {
        let d = self.codebook.descriptor_len();
        self.vlad.resize(frames.len() * d, 0.0);
        let mut times = FrameTimes::default();
        for ((rgb, w, h), out) in frames.iter().zip(self.vlad.chunks_mut(d)) {
            self.stages.encode(rgb, *w, *h, &self.codebook, out, &mut times);
        }
        match &self.projection {
            Some(p) => p.apply(&self.vlad, &mut self.out, &mut self.scratch),
            None => {
                self.out.clear();
                self.out.extend_from_slice(&self.vlad);
            }
        }
    }
}

/// A pipeline's encoder: images in, descriptors out, with the CLI's stages and
/// numerics.
#[pyclass(module = "camal")]
struct Encoder {
    inner: std::sync::Mutex<EncoderState>,
}

fn frame_of(view: ArrayView3<'_, u8>) -> PyResult<(Vec<u8>, usize, usize)> {
    let (h, w, c) = view.dim();
    if c != 3 || h == 0 || w == 0 {
        return Err(PyValueError::new_err(format!("an image must be (H, W, 3) uint8 RGB, got ({h}, {w}, {c})")));
    }
    let rgb: Vec<u8> = match view.as_slice() {
        Some(s) => s.to_vec(),
        None => view.iter().copied().collect(),
    };
    Ok((rgb, w, h))
}

#[pymethods]
impl Encoder {
    /// Encodes images: a uint8 array `(N, H, W, 3)`, or a list of `(H, W, 3)` arrays of
    /// any sizes. Returns the descriptors as float32 `(N, D)`.
    fn encode<'py>(&self, py: Python<'py>, images: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let mut frames = Vec::new();
        if let Ok(batch) = images.extract::<PyReadonlyArray4<'py, u8>>() {
            for view in batch.as_array().outer_iter() {
                frames.push(frame_of(view)?);
            }
        } else if let Ok(list) = images.downcast::<PyList>() {
            for item in list.iter() {
                let a = item
                    .extract::<numpy::PyReadonlyArray3<'py, u8>>()
                    .map_err(|_| PyTypeError::new_err("each image must be a uint8 numpy array (H, W, 3)"))?;
                frames.push(frame_of(a.as_array())?);
            }
        } else {
            return Err(PyTypeError::new_err(
                "images must be a uint8 array (N, H, W, 3) or a list of (H, W, 3) arrays",
            ));
        }
        let n = frames.len();
        let inner = &self.inner;
        // Locked without the GIL: another thread's encode may hold the encoder.
        let (dim, out) = py
            .allow_threads(|| {
                let mut state = inner.lock().ok()?;
                state.encode(&frames);
                Some((state.dim(), state.out.clone()))
            })
            .ok_or_else(|| PyValueError::new_err("the encoder failed earlier"))?;
        let arr = Array2::from_shape_vec((n, dim), out).map_err(|e| PyValueError::new_err(e.to_string()))?;
        Ok(arr.into_pyarray(py))
    }

    /// Floats per descriptor.
    #[getter]
    fn dim(&self) -> PyResult<usize> {
        Ok(self.inner.lock().map_err(|_| PyValueError::new_err("the encoder failed earlier"))?.dim())
    }
}

/// Decodes one image message (as an MCAP reader gives it) to RGB8 `(H, W, 3)`:
/// ROS 1 and ROS 2 `sensor_msgs` Image and CompressedImage, Foxglove RawImage and
/// CompressedImage in protobuf or JSON. `schema_encoding` defaults to the one that goes
/// with `message_encoding` (cdr: ros2msg, ros1: ros1msg, protobuf, json: jsonschema).
#[pyfunction]
#[pyo3(signature = (schema_name, message_encoding, data, schema_encoding=None))]
fn decode_image<'py>(
    py: Python<'py>,
    schema_name: &str,
    message_encoding: &str,
    data: &[u8],
    schema_encoding: Option<&str>,
) -> PyResult<Bound<'py, PyArray3<u8>>> {
    let schema_encoding = schema_encoding.unwrap_or(match message_encoding {
        "cdr" => "ros2msg",
        "ros1" => "ros1msg",
        "protobuf" => "protobuf",
        "json" => "jsonschema",
        _ => "",
    });
    let kind = classify(schema_name, schema_encoding, message_encoding).ok_or_else(|| {
        CamalError::new_err(format!(
            "not an image message camal reads: schema {schema_name:?} ({schema_encoding}), message encoding {message_encoding:?}"
        ))
    })?;
    let mut frame = Frame::default();
    py.allow_threads(|| decode(kind, data, &mut frame))
        .map_err(|e| CamalError::new_err(format!("{schema_name} message: {e}")))?;
    let arr = numpy::ndarray::Array3::from_shape_vec((frame.height, frame.width, 3), frame.rgb)
        .map_err(|e| PyValueError::new_err(e.to_string()))?;
    Ok(arr.into_pyarray(py))
}

/// Indices and scores, each `(M, k)`.
type SearchResult<'py> = (Bound<'py, PyArray2<i64>>, Bound<'py, PyArray2<f32>>);

/// A reference database (a map): descriptors of reference frames with their stamps and
/// names. Opened files are memory-mapped; rows are checked before they are searched.
#[pyclass(module = "camal", frozen)]
struct Database {
    db: Arc<Db>,
}

#[pymethods]
impl Database {
    /// Opens a database file written by `camal index` (or `Database.save`),
    /// memory-mapped, every row checked (checksums, finite, unit length).
    #[staticmethod]
    fn open(py: Python<'_>, path: PathBuf) -> PyResult<Database> {
        let db = py.allow_threads(|| Db::load(&path)).map_err(err)?;
        Ok(Database { db: Arc::new(db) })
    }

    /// Builds a database from descriptors `(N, D)` (unit length, as an encoder gives
    /// them), with each frame's stamp (ns), name and index in its traverse (default:
    /// 0..N), stored as f16 (default) or i8.
    #[staticmethod]
    #[pyo3(signature = (descriptors, stamps_ns=None, names=None, frame_indices=None, storage="f16"))]
    fn build(
        descriptors: PyReadonlyArray2<'_, f32>,
        stamps_ns: Option<Vec<i64>>,
        names: Option<Vec<String>>,
        frame_indices: Option<Vec<i64>>,
        storage: &str,
    ) -> PyResult<Database> {
        let a = descriptors.as_array();
        let (n, dim) = a.dim();
        for (what, len) in [
            ("stamps_ns", stamps_ns.as_ref().map(Vec::len)),
            ("names", names.as_ref().map(Vec::len)),
            ("frame_indices", frame_indices.as_ref().map(Vec::len)),
        ] {
            if let Some(len) = len.filter(|&l| l != n) {
                return Err(PyValueError::new_err(format!("{what} has {len} entries for {n} descriptors")));
            }
        }
        let mut db = Db::new(dim, "python".into(), String::new());
        db.set_storage(match storage {
            "f16" => Storage::F16,
            "i8" => Storage::I8,
            s => return Err(PyValueError::new_err(format!("storage must be \"f16\" or \"i8\", not {s:?}"))),
        });
        let mut row = vec![0f32; dim];
        for (i, r) in a.outer_iter().enumerate() {
            row.iter_mut().zip(r.iter()).for_each(|(d, s)| *d = *s);
            Db::check_descriptor(&row).map_err(|e| PyValueError::new_err(format!("descriptor {i}: {e}")))?;
            let index = frame_indices.as_ref().map_or(i as i64, |f| f[i]);
            let stamp = stamps_ns.as_ref().map_or(i as i64, |s| s[i]);
            db.push(&row, index, stamp, names.as_ref().map_or("", |v| v[i].as_str()));
        }
        Ok(Database { db: Arc::new(db) })
    }

    /// Writes the database (atomically: a reader never sees a partial file).
    fn save(&self, py: Python<'_>, path: PathBuf) -> PyResult<()> {
        let db = self.db.clone();
        py.allow_threads(|| db.save(&path)).map_err(err)
    }

    /// The `k` best references of each query `(M, D)`, best first, by cosine score,
    /// exactly as `camal match` ranks them: `(indices, scores)`, each `(M, k)`; indices
    /// are positions in the reference traverse (as in matches.csv).
    #[pyo3(signature = (queries, k=10))]
    fn search<'py>(
        &self,
        py: Python<'py>,
        queries: PyReadonlyArray2<'py, f32>,
        k: usize,
    ) -> PyResult<SearchResult<'py>> {
        let q = queries.as_array();
        let (m, dim) = q.dim();
        if dim != self.db.dim {
            return Err(PyValueError::new_err(format!("queries have {dim} dimensions, the database {}", self.db.dim)));
        }
        let k = k.min(self.db.len());
        let flat: Vec<f32> = q.iter().copied().collect();
        let db = self.db.clone();
        let found = py.allow_threads(|| camal::matcher::match_all(&db, &flat, k));
        let mut idx = Array2::<i64>::from_elem((m, k), -1);
        let mut sc = Array2::<f32>::from_elem((m, k), f32::NAN);
        for (i, cands) in found.iter().enumerate() {
            for (j, c) in cands.iter().enumerate().take(k) {
                idx[[i, j]] = self.db.frame_index(c.reference) as i64;
                sc[[i, j]] = c.score;
            }
        }
        Ok((idx.into_pyarray(py), sc.into_pyarray(py)))
    }

    /// The stored descriptors as float32 `(N, D)` (widened from their storage).
    fn descriptors<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f32>> {
        let (n, d) = (self.db.len(), self.db.dim);
        let mut out = Vec::with_capacity(n * d);
        for i in 0..n {
            out.extend(self.db.descriptor_f32(i));
        }
        Array2::from_shape_vec((n, d), out).expect("n x d floats").into_pyarray(py)
    }

    fn __len__(&self) -> usize {
        self.db.len()
    }

    /// Floats per descriptor.
    #[getter]
    fn dim(&self) -> usize {
        self.db.dim
    }

    /// Each reference's stamp (ns).
    #[getter]
    fn stamps_ns(&self) -> Vec<i64> {
        self.db.stamps_ns.to_vec()
    }

    /// Each reference's name (file or topic).
    #[getter]
    fn names(&self) -> Vec<String> {
        self.db.names.to_vec()
    }

    /// Each reference's position in its traverse.
    #[getter]
    fn frame_indices(&self) -> Vec<usize> {
        (0..self.db.len()).map(|r| self.db.frame_index(r)).collect()
    }

    fn __repr__(&self) -> String {
        format!("camal.Database({} references x {} dims)", self.db.len(), self.db.dim)
    }
}

/// The metrics camal reports (METHOD.md section 2) on any score source: `top` (per
/// query, reference indices best first), each query's best score, the number of
/// references, and the ground truth as a `tolerance` (frames either side) or `truth`
/// (per query, its correct references). Returns a dict: `recall_at` {1, 5, 10},
/// `auc_pr`, `extended_precision`, and the curve (`precision`, `recall`).
#[pyfunction]
#[pyo3(signature = (top, best_scores, references, tolerance=None, truth=None))]
fn evaluate<'py>(
    py: Python<'py>,
    top: Vec<Vec<usize>>,
    best_scores: Vec<f64>,
    references: usize,
    tolerance: Option<usize>,
    truth: Option<Vec<Vec<usize>>>,
) -> PyResult<Bound<'py, PyDict>> {
    let gt = match (tolerance, truth) {
        (Some(t), None) => GroundTruth::Tolerance(t),
        (None, Some(l)) => GroundTruth::Lists(l),
        _ => return Err(PyValueError::new_err("give exactly one of tolerance= and truth=")),
    };
    if top.len() != best_scores.len() {
        return Err(PyValueError::new_err(format!("{} rankings for {} best scores", top.len(), best_scores.len())));
    }
    let m = py.allow_threads(|| eval_metrics(&top, &best_scores, references, &gt));
    let d = PyDict::new(py);
    let recall = PyDict::new(py);
    for (n, r) in &m.recall_at {
        recall.set_item(n, r)?;
    }
    d.set_item("queries", m.queries)?;
    d.set_item("references", m.references)?;
    d.set_item("recall_at", recall)?;
    d.set_item("auc_pr", m.auc_pr)?;
    d.set_item("extended_precision", m.extended_precision)?;
    d.set_item("precision", m.curve.precision.clone())?;
    d.set_item("recall", m.curve.recall.clone())?;
    Ok(d)
}

#[pymodule]
fn _camal(m: &Bound<'_, PyModule>) -> PyResult<()> {
    // Keeps camal's CPU check (it runs when the module is loaded) linked in.
    camal::cpu::checked();
    m.add("CamalError", m.py().get_type::<CamalError>())?;
    m.add_class::<Pipeline>()?;
    m.add_class::<Encoder>()?;
    m.add_class::<Database>()?;
    m.add_function(wrap_pyfunction!(decode_image, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
