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

use camal::database::{Database as Db, Storage};
use camal::encoder::Encoder as StageEncoder;
use camal::eval::{evaluate as eval_metrics, GroundTruth};
use camal::job::Job;
use camal::matcher::Candidate;
use camal::matching::{match_encoded, match_log, EncodedElsewhere};
use camal::overrides::Overrides;
use camal::projection::Projection;
use camal::sink::attention::AttentionRenderer;
use camal::source::messages::{classify, decode};
use camal::source::Frame;
use camal::timing::FrameTimes;
use camal::vlad::Codebook;
use pyo3::pybacked::PyBackedBytes;
use pyo3_stub_gen::derive::{gen_stub_pyclass, gen_stub_pyfunction, gen_stub_pymethods};
use pyo3_stub_gen::{define_stub_info_gatherer, module_variable};

pyo3_stub_gen::create_exception!(
    camal._camal,
    CamalError,
    pyo3::exceptions::PyException,
    "An error of camal, with the CLI's message."
);

fn err(e: camal::Error) -> PyErr {
    CamalError::new_err(e.to_string())
}

/// The pipeline-file overrides the CLI takes, as keyword arguments: the same
/// [`Overrides`] type, through serde (paths may be `str` or `os.PathLike`).
fn parse_overrides(py: Python<'_>, kw: Option<&Bound<'_, PyDict>>) -> PyResult<Overrides> {
    let mut ov = match kw {
        None => Overrides::default(),
        Some(kw) => {
            let fspath = py.import("os")?.getattr("fspath")?;
            let args = pyo3::types::PyDict::new(py);
            args.set_item("default", fspath)?;
            let json: String = py.import("json")?.call_method("dumps", (kw,), Some(&args))?.extract()?;
            serde_json::from_str(&json).map_err(|e| {
                let e = e.to_string();
                let what = if e.starts_with("unknown field") { "unknown override" } else { "override" };
                PyTypeError::new_err(format!("{what}: {e}"))
            })?
        }
    };
    // A library call never records to Rerun.
    ov.no_rerun = true;
    Ok(ov)
}

/// A pipeline file, resolved with overrides, with its model loaded.
#[gen_stub_pyclass]
#[pyclass(module = "camal._camal", frozen)]
struct Pipeline {
    job: Arc<Job>,
    /// What it was loaded from, for the jobs of its own that writing calls open.
    path: PathBuf,
    overrides: Overrides,
}

impl Pipeline {
    /// A job of this pipeline of its own (each run holds its output directory's lock).
    fn job(&self, with: impl FnOnce(&mut Overrides)) -> camal::Result<Job> {
        let mut ov = self.overrides.clone();
        with(&mut ov);
        Job::open(&self.path, &ov)
    }
}

/// A run's summary as a dict (summary.json's contents), or the error that stopped it
/// (its outputs then hold what was done before).
fn summary_of(py: Python<'_>, outcome: camal::sink::Outcome) -> PyResult<Bound<'_, PyAny>> {
    let json = serde_json::to_string(&outcome.summary).map_err(|e| PyValueError::new_err(e.to_string()))?;
    if let Some(e) = outcome.stopped {
        return Err(err(e));
    }
    py.import("json")?.call_method1("loads", (json,))
}

/// `(N, D)` float32 rows as one flat vector, refused unless `D == dim`.
fn rows_of(a: &PyReadonlyArray2<'_, f32>, dim: usize, what: &str) -> PyResult<Vec<f32>> {
    let a = a.as_array();
    if a.ncols() != dim {
        return Err(PyValueError::new_err(format!("{what} have {} dimensions, this pipeline's {dim}", a.ncols())));
    }
    Ok(a.iter().copied().collect())
}

fn check_len(what: &str, len: Option<usize>, n: usize) -> PyResult<()> {
    match len.filter(|&l| l != n) {
        Some(len) => Err(PyValueError::new_err(format!("{what} has {len} entries for {n} descriptors"))),
        None => Ok(()),
    }
}

#[gen_stub_pymethods]
#[pymethods]
impl Pipeline {
    /// Loads a pipeline file; keyword arguments override it as the CLI's options do,
    /// through the same type (`camal::Overrides`): reference, query, ground_truth,
    /// tolerance, output, model, model_dir, topics, start, end, every, stamp
    /// ("log-time" or "header"), bad_frames ("fail" or "skip"), cnn_mode ("throughput"
    /// or "latency"), copy_input, no_mcap, no_sequence, lag. A library call never
    /// records to Rerun.
    #[staticmethod]
    #[pyo3(signature = (path, **overrides))]
    fn load(py: Python<'_>, path: PathBuf, overrides: Option<&Bound<'_, PyDict>>) -> PyResult<Pipeline> {
        let ov = parse_overrides(py, overrides)?;
        let job = py.allow_threads(|| Job::open(&path, &ov)).map_err(err)?;
        Ok(Pipeline { job: Arc::new(job), path, overrides: ov })
    }

    /// Writes a map of this pipeline (what `camal index` writes, which `camal match`
    /// accepts) from descriptors `(N, D)` as `encoder().encode` gives them, with each
    /// frame's stamp (ns), name (topic or file) and position in its traverse (default:
    /// 0..N): one database at `path`, or `shards` files beside it
    /// (`NAME-00-of-04.camaldb`, ...), each with its index when the pipeline has
    /// `[index]`. Returns the files written.
    #[pyo3(signature = (path, descriptors, stamps_ns, names=None, frame_indices=None, shards=1))]
    #[allow(clippy::too_many_arguments)]
    fn write_map(
        &self,
        py: Python<'_>,
        path: PathBuf,
        descriptors: PyReadonlyArray2<'_, f32>,
        stamps_ns: Vec<i64>,
        names: Option<Vec<String>>,
        frame_indices: Option<Vec<i64>>,
        shards: usize,
    ) -> PyResult<Vec<PathBuf>> {
        let n = descriptors.as_array().nrows();
        check_len("stamps_ns", Some(stamps_ns.len()), n)?;
        check_len("names", names.as_ref().map(Vec::len), n)?;
        check_len("frame_indices", frame_indices.as_ref().map(Vec::len), n)?;
        let job = py.allow_threads(|| self.job(|_| {})).map_err(err)?;
        let (cb, projection) = py.allow_threads(|| job.trained()).map_err(err)?;
        let mut db = job.new_database(&cb, projection.as_deref());
        let flat = rows_of(&descriptors, db.dim, "descriptors")?;
        for (i, row) in flat.chunks_exact(db.dim.max(1)).enumerate() {
            Db::check_descriptor(row).map_err(|e| PyValueError::new_err(format!("descriptor {i}: {e}")))?;
            let index = frame_indices.as_ref().map_or(i as i64, |f| f[i]);
            db.push(row, index, stamps_ns[i], names.as_ref().map_or("", |v| v[i].as_str()));
        }
        // The map's directory is this job's output while it writes (its lock held).
        let dir =
            path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(std::path::Path::new(".")).to_path_buf();
        let job = job.with_output(dir);
        py.allow_threads(|| {
            job.output_dir()?;
            camal::map::write_map(&job, &mut db, &path, shards)
        })
        .map_err(err)
    }

    /// `camal match --query QUERY` in this process: the CLI's streaming pipeline on the
    /// log (or folder), matched against the map (`databases`: one database or its
    /// shards; default: the output directory's `reference.camaldb`), with matches.csv,
    /// results.mcap and summary.json written into `results`. `cores`: the cores the run
    /// may use (default: all; a Ray actor running one log gives 1). Returns the summary.
    #[pyo3(signature = (query, results, databases=None, cores=None))]
    fn match_log<'py>(
        &self,
        py: Python<'py>,
        query: PathBuf,
        results: PathBuf,
        databases: Option<Vec<PathBuf>>,
        cores: Option<usize>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let mut job = py.allow_threads(|| self.job(|ov| ov.query = Some(query.clone()))).map_err(err)?;
        if let Some(c) = cores {
            // One CNN worker with `c` threads; the light stages get one worker each.
            let rt = &mut job.pipeline.runtime;
            (rt.cnn, rt.cnn_threads, rt.decoders, rt.regions, rt.vlad) = (1, c.max(1), 1, 1, 1);
        }
        let paths = databases.unwrap_or_else(|| vec![camal::map::default_database(&job.pipeline.output)]);
        let outcome = py.allow_threads(|| match_log(job, &paths, &results)).map_err(err)?;
        summary_of(py, outcome)
    }

    /// `camal match` on a query log whose frames were encoded elsewhere (an encoder, a
    /// Ray actor): `descriptors` `(N, D)` in frame order with each frame's stamp (ns),
    /// name and position (default: 0..N) and, optionally, the encoder's stage times
    /// `(N, 3)` ms (cnn, regions, vlad). Matches against the map (`databases`: one
    /// database or its shards; default: the output directory's `reference.camaldb`),
    /// runs the sequence stage when the pipeline has one, and writes matches.csv,
    /// results.mcap and summary.json into `results`, as `camal match --query QUERY`
    /// does; `attention`: each frame's heatmap (`encode(..., details=True)`), written
    /// when the pipeline writes heatmaps. Returns the summary (summary.json's contents).
    #[pyo3(signature = (query, descriptors, stamps_ns, results, databases=None, names=None, frame_indices=None, times=None, attention=None))]
    #[allow(clippy::too_many_arguments)]
    fn match_encoded<'py>(
        &self,
        py: Python<'py>,
        query: PathBuf,
        descriptors: PyReadonlyArray2<'py, f32>,
        stamps_ns: Vec<i64>,
        results: PathBuf,
        databases: Option<Vec<PathBuf>>,
        names: Option<Vec<String>>,
        frame_indices: Option<Vec<usize>>,
        times: Option<PyReadonlyArray2<'py, f64>>,
        attention: Option<Vec<PyBackedBytes>>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let n = descriptors.as_array().nrows();
        if let Some(a) = attention.as_ref().filter(|a| a.len() != n) {
            return Err(PyValueError::new_err(format!("attention has {} entries for {n} descriptors", a.len())));
        }
        check_len("stamps_ns", Some(stamps_ns.len()), n)?;
        check_len("names", names.as_ref().map(Vec::len), n)?;
        check_len("frame_indices", frame_indices.as_ref().map(Vec::len), n)?;
        let times = times.map(|t| t.as_array().to_owned());
        if let Some(t) = &times {
            if t.dim() != (n, 3) {
                return Err(PyValueError::new_err(format!("times must be ({n}, 3), got {:?}", t.dim())));
            }
        }
        let frames: Vec<EncodedElsewhere> = (0..n)
            .map(|i| EncodedElsewhere {
                index: frame_indices.as_ref().map_or(i, |f| f[i]),
                stamp_ns: stamps_ns[i],
                name: names.as_ref().map_or(String::new(), |v| v[i].clone()),
                times: times.as_ref().map_or_else(FrameTimes::default, |t| FrameTimes {
                    cnn: t[[i, 0]],
                    regions: t[[i, 1]],
                    vlad: t[[i, 2]],
                    ..FrameTimes::default()
                }),
                attention: attention.as_ref().map_or_else(Vec::new, |a| a[i].to_vec()),
            })
            .collect();
        let flat: Vec<f32> = descriptors.as_array().iter().copied().collect();
        let job = py.allow_threads(|| self.job(|ov| ov.query = Some(query.clone()))).map_err(err)?;
        let paths = databases.unwrap_or_else(|| vec![camal::map::default_database(&job.pipeline.output)]);
        let outcome = py.allow_threads(|| match_encoded(job, &paths, &results, &frames, &flat)).map_err(err)?;
        summary_of(py, outcome)
    }

    /// The encoder of this pipeline: its codebook (the named file, or trained on the
    /// reference traverse and cached in the output directory, as the CLI does) and its
    /// projection, when the pipeline has one. `threads`: the CNN's (default: all cores).
    #[pyo3(signature = (threads=None))]
    fn encoder(&self, py: Python<'_>, threads: Option<usize>) -> PyResult<Encoder> {
        let job = self.job.clone();
        let (codebook, projection) = py.allow_threads(|| job.trained()).map_err(err)?;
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
                times: Vec::new(),
                renderer: AttentionRenderer::new(),
                attention: Vec::new(),
                reduced: Vec::new(),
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
    /// The last call's stage times, 3 a frame (cnn, regions, vlad).
    times: Vec<f64>,
    renderer: AttentionRenderer,
    /// The last call's attention heatmaps (JPEG), when asked for.
    attention: Vec<Vec<u8>>,
    /// A camera-size frame reduced for the CNN's input.
    reduced: Vec<u8>,
}

impl EncoderState {
    fn dim(&self) -> usize {
        self.projection.as_ref().map_or(self.codebook.descriptor_len(), |p| p.dims())
    }

    /// Encodes frames into `self.out`, one descriptor a row; with `attention`, renders
    /// each frame's heatmap as `camal match` writes it into results.mcap.
    fn encode(&mut self, frames: &[Frame], attention: bool) -> camal::Result<()> {
        let d = self.codebook.descriptor_len();
        self.vlad.resize(frames.len() * d, 0.0);
        self.times.clear();
        self.attention.clear();
        let input = &self.stages.spec().input;
        let fit = camal::source::Fit { width: input.width, height: input.height };
        for (f, out) in frames.iter().zip(self.vlad.chunks_mut(d)) {
            let mut times = FrameTimes::default();
            // A camera-size frame is reduced as the CLI's decode stage reduces it, so the
            // descriptors are the CLI's (a frame at most twice the input is used as is).
            let (rgb, w, h) = if fit.reduces(f.width, f.height) {
                let (w, h) = camal::source::fit::reduce(&f.rgb, (f.width, f.height), fit, &mut self.reduced)
                    .map_err(|reason| camal::Error::Image { path: "frame".into(), reason })?;
                (&self.reduced[..], w, h)
            } else {
                (&f.rgb[..], f.width, f.height)
            };
            self.stages.encode(rgb, w, h, &self.codebook, out, &mut times);
            self.times.extend([times.cnn, times.regions, times.vlad]);
            if attention {
                let layers: Vec<_> = self.stages.layer_regions().iter().collect();
                let mut jpeg = Vec::new();
                self.renderer.render_jpeg(f, &layers, self.stages.spec().layer_shapes(), &mut jpeg)?;
                self.attention.push(jpeg);
            }
        }
        match &self.projection {
            Some(p) => p.apply(&self.vlad, &mut self.out, &mut self.scratch),
            None => {
                self.out.clear();
                self.out.extend_from_slice(&self.vlad);
            }
        }
        Ok(())
    }
}

/// A pipeline's encoder: images in, descriptors out, with the CLI's stages and
/// numerics.
#[gen_stub_pyclass]
#[pyclass(module = "camal._camal")]
struct Encoder {
    inner: std::sync::Mutex<EncoderState>,
}

fn frame_of(view: ArrayView3<'_, u8>) -> PyResult<Frame> {
    let (h, w, c) = view.dim();
    if c != 3 || h == 0 || w == 0 {
        return Err(PyValueError::new_err(format!("an image must be (H, W, 3) uint8 RGB, got ({h}, {w}, {c})")));
    }
    let rgb: Vec<u8> = match view.as_slice() {
        Some(s) => s.to_vec(),
        None => view.iter().copied().collect(),
    };
    Ok(Frame { width: w, height: h, rgb, ..Frame::default() })
}

#[gen_stub_pymethods]
#[pymethods]
impl Encoder {
    /// Encodes images: a uint8 array `(N, H, W, 3)`, or a list of `(H, W, 3)` arrays of
    /// any sizes. Returns the descriptors as float32 `(N, D)`; with `details`, a dict:
    /// `descriptors`, `stage_times` (float64 `(N, 3)` ms: cnn, regions, vlad) and
    /// `attention` (each frame's heatmap, JPEG bytes, as results.mcap carries it).
    #[pyo3(signature = (images, details=false))]
    fn encode<'py>(&self, py: Python<'py>, images: &Bound<'py, PyAny>, details: bool) -> PyResult<Bound<'py, PyAny>> {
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
        let (dim, out, times, attention) = py.allow_threads(|| {
            let mut state = inner.lock().map_err(|_| CamalError::new_err("the encoder failed earlier"))?;
            state.encode(&frames, details).map_err(err)?;
            Ok::<_, PyErr>((
                state.dim(),
                state.out.clone(),
                std::mem::take(&mut state.times),
                std::mem::take(&mut state.attention),
            ))
        })?;
        let arr = Array2::from_shape_vec((n, dim), out).map_err(|e| PyValueError::new_err(e.to_string()))?;
        let arr = arr.into_pyarray(py).into_any();
        if !details {
            return Ok(arr);
        }
        let t = Array2::from_shape_vec((n, 3), times).map_err(|e| PyValueError::new_err(e.to_string()))?;
        let d = PyDict::new(py);
        d.set_item("descriptors", arr)?;
        d.set_item("stage_times", t.into_pyarray(py))?;
        let jpegs: Vec<Bound<'py, pyo3::types::PyBytes>> =
            attention.iter().map(|j| pyo3::types::PyBytes::new(py, j)).collect();
        d.set_item("attention", PyList::new(py, jpegs)?)?;
        Ok(d.into_any())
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
#[gen_stub_pyfunction]
#[pyfunction]
#[pyo3(signature = (schema_name, message_encoding, data, schema_encoding=None))]
fn decode_image<'py>(
    py: Python<'py>,
    schema_name: &str,
    message_encoding: &str,
    data: PyBackedBytes,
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
    py.allow_threads(|| decode(kind, &data, &mut frame))
        .map_err(|e| CamalError::new_err(format!("{schema_name} message: {e}")))?;
    let arr = numpy::ndarray::Array3::from_shape_vec((frame.height, frame.width, 3), frame.rgb)
        .map_err(|e| PyValueError::new_err(e.to_string()))?;
    Ok(arr.into_pyarray(py))
}

/// Decodes an image file's bytes (PNG or JPEG, as in an image folder) to RGB8
/// `(H, W, 3)` with the decoder the CLI uses (EXIF orientation applied); `name` names
/// the file in errors.
#[gen_stub_pyfunction]
#[pyfunction]
#[pyo3(signature = (data, name="image"))]
fn decode_image_file<'py>(py: Python<'py>, data: PyBackedBytes, name: &str) -> PyResult<Bound<'py, PyArray3<u8>>> {
    let mut frame = Frame::default();
    py.allow_threads(|| camal::source::images::decode_into(&data, std::path::Path::new(name), &mut frame))
        .map_err(err)?;
    let arr = numpy::ndarray::Array3::from_shape_vec((frame.height, frame.width, 3), frame.rgb)
        .map_err(|e| PyValueError::new_err(e.to_string()))?;
    Ok(arr.into_pyarray(py))
}

/// Indices and scores, each `(M, k)`.
type SearchResult<'py> = (Bound<'py, PyArray2<i64>>, Bound<'py, PyArray2<f32>>);

/// A reference database (a map): descriptors of reference frames with their stamps and
/// names. Opened files are memory-mapped; rows are checked before they are searched.
#[gen_stub_pyclass]
#[pyclass(module = "camal._camal", frozen)]
struct Database {
    db: Arc<Db>,
}

#[gen_stub_pymethods]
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
#[gen_stub_pyfunction]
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
        (None, Some(l)) => GroundTruth::Lists(camal::eval::TruthRows::from_lists(l)),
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

/// The order in which `camal` reads frames known only by their stamps (ns; -1 for an
/// image folder's) and names (topics or file names), such as the rows a distributed
/// reader returned in no particular order: by log time, ties by name (a folder: by
/// file name). Returns the frames' positions in that order.
#[gen_stub_pyfunction]
#[pyfunction]
fn frame_order(stamps_ns: Vec<i64>, names: Vec<String>) -> PyResult<Vec<usize>> {
    check_len("names", Some(names.len()), stamps_ns.len())?;
    let names: Vec<&str> = names.iter().map(String::as_str).collect();
    Ok(camal::source::frame_order(&stamps_ns, &names))
}

/// Each query's `k` best references over the shards of one map (written by
/// `Pipeline.write_map(..., shards=N)`), merged exactly: the same indices and scores as
/// one database holding every shard's rows (ties to the lower reference), as
/// `camal match` merges them.
#[gen_stub_pyfunction]
#[pyfunction]
#[pyo3(signature = (shards, queries, k=10))]
fn search_shards<'py>(
    py: Python<'py>,
    shards: Vec<PyRef<'py, Database>>,
    queries: PyReadonlyArray2<'py, f32>,
    k: usize,
) -> PyResult<SearchResult<'py>> {
    let q = queries.as_array();
    let (m, dim) = q.dim();
    if let Some(s) = shards.iter().find(|s| s.db.dim != dim) {
        return Err(PyValueError::new_err(format!("queries have {dim} dimensions, a shard {}", s.db.dim)));
    }
    let dbs: Vec<Arc<Db>> = shards.iter().map(|s| s.db.clone()).collect();
    let k = k.min(dbs.iter().map(|d| d.len()).sum());
    let flat: Vec<f32> = q.iter().copied().collect();
    let merged = py.allow_threads(|| {
        let found: Vec<Vec<Vec<Candidate>>> = dbs
            .iter()
            .map(|db| {
                let mut f = camal::matcher::match_all(db, &flat, k.min(db.len()));
                for c in f.iter_mut().flatten() {
                    c.reference = db.frame_index(c.reference);
                }
                f
            })
            .collect();
        (0..m)
            .map(|i| camal::matcher::merge(&found.iter().map(|f| &f[i][..]).collect::<Vec<_>>(), k))
            .collect::<Vec<_>>()
    });
    let mut idx = Array2::<i64>::from_elem((m, k), -1);
    let mut sc = Array2::<f32>::from_elem((m, k), f32::NAN);
    for (i, cands) in merged.iter().enumerate() {
        for (j, c) in cands.iter().enumerate().take(k) {
            idx[[i, j]] = c.reference as i64;
            sc[[i, j]] = c.score;
        }
    }
    Ok((idx.into_pyarray(py), sc.into_pyarray(py)))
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
    m.add_function(wrap_pyfunction!(decode_image_file, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate, m)?)?;
    m.add_function(wrap_pyfunction!(frame_order, m)?)?;
    m.add_function(wrap_pyfunction!(search_shards, m)?)?;
    // What `camal.ray` reads, as the CLI reads it.
    m.add("IMAGE_SCHEMAS", camal::source::IMAGE_SCHEMAS.to_vec())?;
    let extensions: Vec<String> =
        camal::source::IMAGE_EXTENSIONS.iter().flat_map(|e| [e.to_string(), e.to_ascii_uppercase()]).collect();
    m.add("IMAGE_EXTENSIONS", extensions)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}

module_variable!("camal._camal", "IMAGE_SCHEMAS", Vec<String>);
module_variable!("camal._camal", "IMAGE_EXTENSIONS", Vec<String>);
module_variable!("camal._camal", "__version__", String);

// The type stubs (`python/camal/_camal.pyi`) are generated from these signatures and
// doc comments: `cargo run -p camal-python --bin stub_gen`.
define_stub_info_gatherer!(stub_info);
