//! Finding a Caffe model's files: a command line or a pipeline names one of them (or
//! their folder) and the others are looked for beside it, so that a model folder as
//! downloaded works without listing every file.

use std::path::{Path, PathBuf};

use super::Mean;
use crate::error::{Error, Result};

/// The files of one Caffe model. Relative paths are relative to the directory given to
/// [`CaffeModel::open`](super::CaffeModel::open).
#[derive(Debug, Clone, PartialEq)]
pub struct CaffeFiles {
    pub prototxt: PathBuf,
    /// None: the architecture only, with zero weights (`camal model inspect`).
    pub weights: Option<PathBuf>,
    /// None: no mean subtraction.
    pub mean: Option<Mean>,
}

impl std::fmt::Display for CaffeFiles {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.prototxt.display())?;
        if let Some(w) = &self.weights {
            write!(f, " + {}", w.display())?;
        }
        Ok(())
    }
}

impl CaffeFiles {
    /// The files of the model a command-line path names: a `.prototxt`, a `.caffemodel`
    /// or a folder; the others are looked for beside it (`deploy.prototxt` or the only
    /// `.prototxt`, the only `.caffemodel`, the only `.npy` / `.binaryproto`).
    pub fn discover(path: &Path) -> Result<CaffeFiles> {
        Self::find(path, None)
    }

    /// [`CaffeFiles::discover`], with the prototxt given when `prototxt` is.
    fn find(path: &Path, prototxt: Option<&Path>) -> Result<CaffeFiles> {
        let dir =
            if path.is_dir() { path.to_path_buf() } else { path.parent().unwrap_or(Path::new(".")).to_path_buf() };
        let dir = if dir.as_os_str().is_empty() { PathBuf::from(".") } else { dir };
        let list = |exts: &[&str]| -> Vec<PathBuf> {
            let mut v: Vec<PathBuf> = std::fs::read_dir(&dir)
                .map(|rd| {
                    rd.filter_map(|e| e.ok().map(|e| e.path()))
                        .filter(|p| p.is_file() && exts.iter().any(|x| has_ext(p, x)))
                        .collect()
                })
                .unwrap_or_default();
            v.sort();
            v
        };
        let several = |what: &str, v: &[PathBuf]| {
            let names: Vec<String> = v.iter().map(|p| p.display().to_string()).collect();
            Error::Model {
                path: dir.to_path_buf(),
                reason: format!(
                    "several {what} files ({}); name the one you mean (a pipeline's [model] section, or `camal model inspect WEIGHTS --prototxt PROTOTXT`)",
                    names.join(", ")
                ),
            }
        };
        let prototxt = if let Some(p) = prototxt {
            p.to_path_buf()
        } else if has_ext(path, "prototxt") {
            path.to_path_buf()
        } else if dir.join("deploy.prototxt").is_file() {
            dir.join("deploy.prototxt")
        } else {
            match list(&["prototxt"]).as_slice() {
                [p] => p.clone(),
                [] => {
                    return Err(Error::Missing {
                        path: dir.to_path_buf(),
                        what: "no .prototxt (the Caffe network definition) in this folder".into(),
                    })
                }
                v => return Err(several(".prototxt", v)),
            }
        };
        let weights = if has_ext(path, "caffemodel") {
            Some(path.to_path_buf())
        } else {
            match list(&["caffemodel"]).as_slice() {
                [] => None,
                [p] => Some(p.clone()),
                v => return Err(several(".caffemodel", v)),
            }
        };
        let mean = match list(&["npy", "binaryproto"]).as_slice() {
            [] => None,
            [p] => Some(Mean::File(p.clone())),
            v => return Err(several("mean (.npy, .binaryproto)", v)),
        };
        Ok(CaffeFiles { prototxt, weights, mean })
    }
}

/// Whether `p` ends in `.ext` (any case).
pub fn has_ext(p: &Path, ext: &str) -> bool {
    p.extension().and_then(|e| e.to_str()).is_some_and(|e| e.eq_ignore_ascii_case(ext))
}

/// The files `camal model inspect MODEL [--prototxt P]` names, when they are a Caffe
/// model; None for the embedded model and camal model files.
pub fn inspect_files(model: &str, prototxt: Option<&Path>) -> Result<Option<CaffeFiles>> {
    let p = Path::new(model);
    let caffe_path = has_ext(p, "prototxt") || has_ext(p, "caffemodel") || (model != "default" && p.is_dir());
    match (caffe_path, prototxt) {
        (false, None) => Ok(None),
        (false, Some(proto)) if model == "default" => Ok(Some(CaffeFiles::discover(proto)?)),
        (false, Some(_)) => Err(Error::Usage(format!(
            "--prototxt goes with a .caffemodel; {model:?} is not one (a camal model file holds its own network)"
        ))),
        (true, None) => Ok(Some(CaffeFiles::discover(p)?)),
        (true, Some(proto)) => Ok(Some(CaffeFiles::find(p, Some(proto))?)),
    }
}
