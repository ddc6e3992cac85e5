//! Image folders: every .png/.jpg/.jpeg in a folder, sorted by file name; the frame
//! index is that order and, having no clock, a frame's stamp is its index.

use std::path::{Path, PathBuf};

use std::sync::Arc;

use super::{Frame, FrameSource, Payload, RawFrame};
use crate::error::{Error, Result};

/// A folder of images, listed.
#[derive(Debug, Clone)]
pub struct ImageFolder {
    pub root: PathBuf,
    pub files: Vec<PathBuf>,
}

/// The file types an image folder's frames are, by extension (in any case).
pub const IMAGE_EXTENSIONS: [&str; 3] = ["png", "jpg", "jpeg"];

fn is_image(p: &Path) -> bool {
    p.extension().and_then(|e| e.to_str()).is_some_and(|e| IMAGE_EXTENSIONS.iter().any(|x| x.eq_ignore_ascii_case(e)))
}

impl ImageFolder {
    /// Lists the images of a folder (not recursive).
    pub fn open(root: &Path) -> Result<ImageFolder> {
        if !root.is_dir() {
            let reason = if root.exists() { "is not a folder of images" } else { "does not exist" };
            return Err(Error::Input { path: root.to_path_buf(), reason: reason.into() });
        }
        let mut files = Vec::new();
        for entry in std::fs::read_dir(root).map_err(|e| Error::io(root, e))? {
            let p = entry.map_err(|e| Error::io(root, e))?.path();
            // Symlinks that lead nowhere (dangling, loops) are kept: reading them fails
            // as a bad frame, instead of the frame silently vanishing from the traverse.
            let link = p.symlink_metadata().is_ok_and(|m| m.file_type().is_symlink());
            if !is_image(&p) {
                continue;
            }
            if p.is_file() || link {
                files.push(p);
            } else {
                // Dropping it would renumber every frame after it; reading a FIFO would
                // block until something writes to it.
                let what = match p.symlink_metadata().map(|m| m.file_type()) {
                    Ok(t) if t.is_dir() => "a folder",
                    _ => "not a regular file (a FIFO, socket or device)",
                };
                return Err(Error::Input {
                    path: p.clone(),
                    reason: format!(
                        "it is named as an image of this folder but is {what}: move it out of the folder, so that \
                         every frame keeps its place"
                    ),
                });
            }
        }
        if files.is_empty() {
            return Err(Error::EmptyFolder { path: root.to_path_buf() });
        }
        files.sort_by(|a, b| a.file_name().cmp(&b.file_name()));
        Ok(ImageFolder { root: root.to_path_buf(), files })
    }

    /// Keeps every `n`-th image (the first, the n+1-th, ...); frame indices are
    /// positions after this selection, as for logs.
    pub fn keep_every(&mut self, n: usize) {
        if n > 1 {
            self.files = self.files.iter().step_by(n).cloned().collect();
        }
    }

    pub fn len(&self) -> usize {
        self.files.len()
    }

    pub fn is_empty(&self) -> bool {
        self.files.is_empty()
    }

    /// A fingerprint of the listing (names, sizes, modification times), so cached
    /// codebooks and databases are reused only for unchanged inputs.
    pub fn fingerprint(&self) -> String {
        use sha2::{Digest, Sha256};
        let mut h = Sha256::new();
        for f in &self.files {
            super::hash_file_identity(&mut h, f);
        }
        format!("sha256:{:x}", h.finalize())
    }
}

impl FrameSource for ImageFolder {
    fn describe(&self) -> String {
        self.root.display().to_string()
    }

    fn len_hint(&self) -> Option<usize> {
        Some(self.files.len())
    }

    fn fingerprint(&self) -> String {
        ImageFolder::fingerprint(self)
    }

    fn stream(&self, keep: &dyn Fn(usize) -> bool, emit: &mut dyn FnMut(RawFrame) -> bool) -> Result<()> {
        for (i, path) in self.files.iter().enumerate() {
            if !keep(i) {
                continue;
            }
            let name: Arc<str> = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default().into();
            if !emit(RawFrame { index: i, stamp_ns: i as i64, name, payload: Payload::File(path.clone()) }) {
                break;
            }
        }
        Ok(())
    }
}

/// Decodes PNG or JPEG bytes to RGB8 in `frame.rgb`, at full size.
pub fn decode_into(bytes: &[u8], path: &Path, frame: &mut Frame) -> Result<()> {
    decode_into_for(bytes, path, frame, None)
}

/// Decodes PNG or JPEG bytes to RGB8 in `frame.rgb`, reduced towards `fit` where the
/// image is more than twice it.
pub fn decode_into_for(bytes: &[u8], path: &Path, frame: &mut Frame, fit: Option<super::Fit>) -> Result<()> {
    // The same decoder as image messages: bounded allocation, EXIF orientation applied,
    // truncated JPEGs reported.
    super::messages::decode_compressed("", bytes, frame, fit)
        .map_err(|reason| Error::Image { path: path.to_path_buf(), reason })?;
    if frame.width == 0 || frame.height == 0 {
        return Err(Error::Image { path: path.to_path_buf(), reason: "image has no pixels".into() });
    }
    Ok(())
}
