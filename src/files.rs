//! Writing files without ever damaging an input or leaving a half-written output.
//!
//! - [`Inputs`] knows every file a run reads by identity (device and inode, links
//!   resolved), so an output path that names one of them, by any path, symlink or hard
//!   link, is refused before anything is written.
//! - [`AtomicFile`] writes beside its destination under a temporary name and renames it
//!   into place when complete: a reader never sees a half-written file, and a failure
//!   never truncates an existing one.
//! - [`DirLock`] is an exclusive lock on an output directory, so two runs cannot write
//!   the same files at once.

/// The names of the files camal writes in an output directory, in one place.
pub mod names {
    /// The reference database (the map) when none is named.
    pub const DATABASE: &str = "reference.camaldb";
    /// The extension of the IVF-PQ index beside a database.
    pub const INDEX_EXTENSION: &str = "camalidx";
    /// The codebook trained on the reference traverse, cached.
    pub const CODEBOOK: &str = "codebook.safetensors";
    /// The projection learned on the reference traverse, cached.
    pub const PROJECTION: &str = "projection.safetensors";
    /// Every query's answer, one row each.
    pub const MATCHES: &str = "matches.csv";
    /// The run's metrics and timing.
    pub const SUMMARY: &str = "summary.json";
    /// The answers, timing and heatmaps as an MCAP log.
    pub const RESULTS: &str = "results.mcap";
}

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// A file's identity: (device, inode) on Unix; the canonical path elsewhere.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
enum Identity {
    #[cfg(unix)]
    Inode(u64, u64),
    #[cfg_attr(unix, allow(dead_code))]
    Path(PathBuf),
}

fn identity(path: &Path) -> Option<Identity> {
    // `metadata` follows symlinks: a link to an input is the input.
    let m = std::fs::metadata(path).ok()?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        let _ = path;
        Some(Identity::Inode(m.dev(), m.ino()))
    }
    #[cfg(not(unix))]
    {
        let _ = m;
        std::fs::canonicalize(path).ok().map(Identity::Path)
    }
}

/// The files a run reads.
#[derive(Debug, Default, Clone)]
pub struct Inputs {
    files: Vec<(Identity, PathBuf)>,
}

impl Inputs {
    /// Adds a file, or every file of a folder (not recursive: traverses are flat).
    pub fn add(&mut self, path: &Path) {
        if path.is_dir() {
            if let Ok(entries) = std::fs::read_dir(path) {
                for e in entries.flatten() {
                    let p = e.path();
                    if let Some(id) = identity(&p) {
                        self.files.push((id, p));
                    }
                }
            }
        } else if let Some(id) = identity(path) {
            self.files.push((id, path.to_path_buf()));
        }
    }

    /// Refuses `output` when it is (by any name) one of the inputs.
    pub fn check(&self, output: &Path) -> Result<()> {
        let Some(id) = identity(output) else { return Ok(()) };
        match self.files.iter().find(|(i, _)| *i == id) {
            Some((_, input)) => Err(Error::Output {
                path: output.to_path_buf(),
                reason: format!(
                    "refusing to write over an input of this run ({}): camal never writes its inputs",
                    input.display()
                ),
            }),
            None => Ok(()),
        }
    }
}

/// A file written under a temporary name beside `path`, renamed into place by
/// [`AtomicFile::commit`]; removed if dropped uncommitted.
#[derive(Debug)]
pub struct AtomicFile {
    path: PathBuf,
    tmp: PathBuf,
    file: Option<BufWriter<File>>,
}

impl AtomicFile {
    /// Creates the temporary file.
    pub fn create(path: &Path) -> Result<AtomicFile> {
        let tmp = temporary_name(path);
        let f = File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
        Ok(AtomicFile { path: path.to_path_buf(), tmp, file: Some(BufWriter::new(f)) })
    }

    /// The temporary file's path (for writers that must open it themselves).
    pub fn temporary_path(&self) -> &Path {
        &self.tmp
    }

    /// The destination.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The writer.
    pub fn writer(&mut self) -> &mut BufWriter<File> {
        self.file.as_mut().expect("an uncommitted AtomicFile has its writer")
    }

    /// Takes the writer out (for writers that own theirs); commit with
    /// [`commit_path`] once it is flushed and closed.
    pub fn into_parts(mut self) -> (BufWriter<File>, PathBuf, PathBuf) {
        let w = self.file.take().expect("an uncommitted AtomicFile has its writer");
        let (tmp, path) = (std::mem::take(&mut self.tmp), std::mem::take(&mut self.path));
        (w, tmp, path)
    }

    /// Flushes, syncs and renames the file into place.
    pub fn commit(mut self) -> Result<()> {
        let w = self.file.take().expect("an uncommitted AtomicFile has its writer");
        let f = w.into_inner().map_err(|e| Error::io(&self.tmp, e.into_error()))?;
        f.sync_all().map_err(|e| Error::io(&self.tmp, e))?;
        drop(f);
        commit_path(&self.tmp, &self.path)?;
        self.tmp = PathBuf::new();
        Ok(())
    }
}

impl Drop for AtomicFile {
    fn drop(&mut self) {
        if !self.tmp.as_os_str().is_empty() {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

impl Write for AtomicFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.writer().write(buf)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.writer().flush()
    }
}

/// The temporary name `path` is written under: hidden, beside it, unique to this
/// process.
pub fn temporary_name(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!(".{name}.camal-{}.tmp", std::process::id()))
}

/// Renames a finished temporary file into place.
pub fn commit_path(tmp: &Path, path: &Path) -> Result<()> {
    std::fs::rename(tmp, path).map_err(|e| Error::io(path, e))
}

/// Writes `bytes` to `path` atomically.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = AtomicFile::create(path)?;
    f.writer().write_all(bytes).map_err(|e| Error::io(path, e))?;
    f.commit()
}

/// An exclusive lock on an output directory, held until dropped.
#[derive(Debug)]
pub struct DirLock {
    _file: File,
}

impl DirLock {
    /// Takes the lock of `dir` (its `.camal.lock`), or says which process holds it.
    pub fn take(dir: &Path) -> Result<DirLock> {
        let path = dir.join(".camal.lock");
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(|e| Error::io(&path, e))?;
        #[cfg(unix)]
        {
            use std::os::unix::io::AsRawFd;
            // SAFETY: flock on a descriptor this function owns; no memory is involved.
            let got = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } == 0;
            if !got {
                let holder = std::fs::read_to_string(&path).unwrap_or_default();
                let holder = holder.trim();
                return Err(Error::Output {
                    path: dir.to_path_buf(),
                    reason: format!(
                        "another camal run{} is writing to this output directory; wait for it or choose another --output",
                        if holder.is_empty() { String::new() } else { format!(" (pid {holder})") }
                    ),
                });
            }
        }
        file.set_len(0).map_err(|e| Error::io(&path, e))?;
        write!(file, "{}", std::process::id()).map_err(|e| Error::io(&path, e))?;
        Ok(DirLock { _file: file })
    }
}
