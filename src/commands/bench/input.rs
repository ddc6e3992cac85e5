//! The drive `camal bench` measures on: `--log` (an MCAP log or an image folder), else
//! the sample drive of the checkout camal was built from when it is there, else frames
//! it generates in a temporary folder, so an installed binary benchmarks anywhere.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// The benchmark's input; a generated folder is removed when this is dropped.
pub(super) struct BenchInput {
    pub(super) path: PathBuf,
    generated: bool,
}

impl Drop for BenchInput {
    fn drop(&mut self) {
        if self.generated {
            let _ = std::fs::remove_dir_all(&self.path);
        }
    }
}

impl BenchInput {
    /// Frames made up here, not a drive.
    pub(super) fn is_generated(&self) -> bool {
        self.generated
    }

    /// `log` if given, else the checkout's `sample_logs/query.mcap`, else 120 generated
    /// frames.
    pub(super) fn find(log: Option<&Path>) -> Result<BenchInput> {
        if let Some(p) = log {
            return Ok(BenchInput { path: p.to_path_buf(), generated: false });
        }
        let sample = Path::new(env!("CARGO_MANIFEST_DIR")).join("sample_logs/query.mcap");
        if sample.is_file() {
            return Ok(BenchInput { path: sample, generated: false });
        }
        let dir = std::env::temp_dir().join(format!("camal-bench-{}", std::process::id()));
        generate(&dir, 120)?;
        eprintln!("no --log and no sample drive beside this build: measuring on {} generated frames", 120);
        Ok(BenchInput { path: dir, generated: true })
    }
}

/// Writes `n` 192x144 JPEGs of a street-like pattern (façades of varying colour and
/// window grids sliding past): textured enough that the regions and VLAD stages do
/// their usual amount of work.
fn generate(dir: &Path, n: usize) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let (w, h) = (192u32, 144u32);
    let hash = |a: u32, b: u32| {
        let mut x = a.wrapping_mul(0x9E37_79B1) ^ b.wrapping_mul(0x85EB_CA77);
        x ^= x >> 15;
        x = x.wrapping_mul(0x2C1B_3C6D);
        x ^ (x >> 12)
    };
    for i in 0..n as u32 {
        let img = image::RgbImage::from_fn(w, h, |x, y| {
            let u = x + 12 * i;
            let building = u / 40;
            let c = hash(building, 1);
            let base = [(c & 0xff) as u8, ((c >> 8) & 0xff) as u8, ((c >> 16) & 0xff) as u8];
            let top = 20 + hash(building, 2) % 50;
            if y < top {
                return image::Rgb([150, 180, 220]);
            }
            let window = (u % 40) % 10 < 6 && (y - top) % 14 < 8 && y < h - 30;
            if window {
                let lit = hash(u / 10, y / 14) % 3 == 0;
                return if lit { image::Rgb([240, 220, 120]) } else { image::Rgb([30, 40, 50]) };
            }
            if y >= h - 30 {
                return image::Rgb([90, 90, 95]);
            }
            base.into()
        });
        let path = dir.join(format!("frame-{i:05}.jpg"));
        img.save(&path).map_err(|e| Error::Output { path: path.clone(), reason: e.to_string() })?;
    }
    Ok(())
}
