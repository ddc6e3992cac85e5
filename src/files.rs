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
    folders: Vec<Identity>,
}

impl Inputs {
    /// Adds a file, or every file of a folder (not recursive: traverses are flat).
    pub fn add(&mut self, path: &Path) {
        if path.is_dir() {
            self.folders.extend(identity(path));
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

    /// Whether `dir` is (by any name) a folder added as an input.
    pub fn is_input_folder(&self, dir: &Path) -> bool {
        identity(dir).is_some_and(|id| self.folders.contains(&id))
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

/// Whether two paths name the same place, links in their directories resolved (the
/// files themselves need not exist).
pub fn same_place(a: &Path, b: &Path) -> bool {
    let place = |p: &Path| {
        let dir = match p.parent() {
            Some(d) if !d.as_os_str().is_empty() => d,
            _ => Path::new("."),
        };
        std::fs::canonicalize(dir).ok().zip(p.file_name().map(|n| n.to_os_string()))
    };
    match (place(a), place(b)) {
        (Some(x), Some(y)) => x == y,
        _ => false,
    }
}

/// Files written under temporary names and committed together: nothing is renamed
/// into place until every file is written (a full disk or a signal part way leaves
/// every old file as it was), and whatever is not committed is removed when dropped.
#[derive(Debug, Default)]
pub struct Staged {
    writes: Vec<(PathBuf, PathBuf)>,
    removes: Vec<PathBuf>,
}

impl Staged {
    /// The temporary path to write `dest`'s new contents to (beside it).
    pub fn stage(&mut self, dest: &Path) -> PathBuf {
        let tmp = temporary_name(dest);
        self.writes.push((tmp.clone(), dest.to_path_buf()));
        tmp
    }

    /// Writes `bytes` as `dest`'s new contents.
    pub fn write(&mut self, dest: &Path, bytes: &[u8]) -> Result<()> {
        let tmp = self.stage(dest);
        std::fs::write(&tmp, bytes).map_err(|e| Error::io(dest, e))
    }

    /// Removes `dest` at commit (a file the new set no longer has).
    pub fn remove(&mut self, dest: &Path) {
        self.removes.push(dest.to_path_buf());
    }

    /// Syncs every file, then renames them into place in the order they were staged,
    /// then removes what is to go.
    pub fn commit(mut self) -> Result<()> {
        for (tmp, dest) in &self.writes {
            File::open(tmp).and_then(|f| f.sync_all()).map_err(|e| Error::io(dest, e))?;
        }
        let writes = std::mem::take(&mut self.writes);
        for (i, (tmp, dest)) in writes.iter().enumerate() {
            if let Err(e) = commit_path(tmp, dest) {
                for (t, _) in &writes[i..] {
                    let _ = std::fs::remove_file(t);
                }
                return Err(e);
            }
        }
        for p in std::mem::take(&mut self.removes) {
            match std::fs::remove_file(&p) {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(Error::io(&p, e)),
                _ => {}
            }
        }
        Ok(())
    }
}

impl Drop for Staged {
    fn drop(&mut self) {
        for (tmp, _) in &self.writes {
            let _ = std::fs::remove_file(tmp);
        }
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
    _lock: Lock,
}

impl DirLock {
    /// Takes the lock of `dir` (its `.camal.lock`), or says which process holds it.
    pub fn take(dir: &Path) -> Result<DirLock> {
        let lock = Lock::take(&dir.join(".camal.lock"), |holder| Error::Output {
            path: dir.to_path_buf(),
            reason: format!(
                "another camal run{holder} is writing to this output directory; wait for it or choose another --output"
            ),
        })?;
        Ok(DirLock { _lock: lock })
    }
}

/// An exclusive lock on a map's database file while a command rewrites it (an index,
/// an append): two appends to one map from different output directories would each
/// read the old map and the second rename would drop the first's drive.
#[derive(Debug)]
pub struct DatabaseLock {
    _lock: Lock,
}

impl DatabaseLock {
    /// Takes the lock of `database` (a hidden `.NAME.lock` beside it), or says which
    /// process holds it.
    pub fn take(database: &Path) -> Result<DatabaseLock> {
        let name = database.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let lock = Lock::take(&database.with_file_name(format!(".{name}.lock")), |holder| Error::Output {
            path: database.to_path_buf(),
            reason: format!(
                "another camal command{holder} is writing this database (an index or an append); wait for it to \
                 finish, then run this one"
            ),
        })?;
        Ok(DatabaseLock { _lock: lock })
    }
}

/// An advisory lock (`flock`) on a lock file holding its holder's pid; released when
/// dropped or when the process ends, however it ends.
#[derive(Debug)]
struct Lock {
    _file: File,
}

impl Lock {
    /// `refused` makes the error from " (pid N)" or "".
    fn take(path: &Path, refused: impl Fn(&str) -> Error) -> Result<Lock> {
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(path)
            .map_err(|e| Error::io(path, e))?;
        #[cfg(unix)]
        {
            use std::os::unix::io::AsRawFd;
            // SAFETY: flock on a descriptor this function owns; no memory is involved.
            let got = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } == 0;
            if !got {
                let holder = std::fs::read_to_string(path).unwrap_or_default();
                let holder = holder.trim();
                return Err(refused(&if holder.is_empty() { String::new() } else { format!(" (pid {holder})") }));
            }
        }
        file.set_len(0).map_err(|e| Error::io(path, e))?;
        write!(file, "{}", std::process::id()).map_err(|e| Error::io(path, e))?;
        Ok(Lock { _file: file })
    }
}
