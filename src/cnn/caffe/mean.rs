//! Mean files, as Caffe models ship them: a mean image (`.npy` or `.binaryproto`)
//! reduced to its three channel means, because camal subtracts one value per channel.

use std::path::{Path, PathBuf};

use prost::Message as _;
use serde::Deserialize;

use super::has_ext;
use super::proto::BlobProto;
use crate::error::{Error, Result};

/// The per-channel mean subtracted from the input: a mean file or the values themselves.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(untagged)]
pub enum Mean {
    /// `[c0, c1, c2]` in the network's channel order (B, G, R for Caffe models), 0..255.
    Values([f32; 3]),
    /// A `.npy` (3 x H x W, or 3 values) or `.binaryproto` (a BlobProto) file.
    File(PathBuf),
}

/// The per-channel mean of a mean file, in file (channel) order: `.npy` or `.binaryproto`.
pub fn load_mean(path: &Path) -> Result<[f32; 3]> {
    let bytes = std::fs::read(path).map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => Error::Missing { path: path.to_path_buf(), what: "mean file not found".into() },
        _ => Error::io(path, e),
    })?;
    let bad =
        |reason: String| Error::Model { path: path.to_path_buf(), reason: format!("not a usable mean file: {reason}") };
    if bytes.starts_with(b"\x93NUMPY") || has_ext(path, "npy") {
        npy_mean(&bytes).map_err(bad)
    } else if has_ext(path, "binaryproto") || has_ext(path, "pb") {
        let blob = BlobProto::decode(bytes.as_slice()).map_err(|e| bad(format!("not a Caffe BlobProto: {e}")))?;
        let (dims, data) = blob.values().map_err(bad)?;
        channel_means(&dims, false, data.len(), |i| data[i] as f64).map_err(bad)
    } else {
        Err(bad("expected a .npy or .binaryproto file".into()))
    }
}

/// Means per channel of a (3,), (3, H, W) or (H, W, 3) array (leading 1s dropped).
fn channel_means(
    dims: &[usize],
    fortran: bool,
    count: usize,
    value: impl Fn(usize) -> f64,
) -> std::result::Result<[f32; 3], String> {
    let d: Vec<usize> = dims.iter().copied().skip_while(|&x| x == 1).collect();
    if d.iter().product::<usize>() != count || count == 0 {
        return Err(format!("shape {dims:?} does not match its {count} values"));
    }
    let chan: Box<dyn Fn(usize) -> usize> = match (d.as_slice(), fortran) {
        ([3], _) => Box::new(|i| i),
        (&[3, h, w], false) => Box::new(move |i| i / (h * w)),
        ([3, _, _], true) => Box::new(|i| i % 3),
        ([_, _, 3], false) => Box::new(|i| i % 3),
        (&[h, w, 3], true) => Box::new(move |i| i / (h * w)),
        _ => return Err(format!("shape {dims:?}: expected 3 channels, as (3,), (3, H, W) or (H, W, 3)")),
    };
    let mut sum = [0f64; 3];
    for i in 0..count {
        sum[chan(i)] += value(i);
    }
    let per = (count / 3) as f64;
    Ok([(sum[0] / per) as f32, (sum[1] / per) as f32, (sum[2] / per) as f32])
}

/// The channel means of a `.npy` array (float32/64 or uint8, either byte order).
fn npy_mean(b: &[u8]) -> std::result::Result<[f32; 3], String> {
    if b.len() < 10 || !b.starts_with(b"\x93NUMPY") {
        return Err("not a .npy file (no \\x93NUMPY magic)".into());
    }
    let (len, start) = match b[6] {
        1 => (u16::from_le_bytes([b[8], b[9]]) as usize, 10),
        2 | 3 if b.len() >= 12 => (u32::from_le_bytes([b[8], b[9], b[10], b[11]]) as usize, 12),
        v => return Err(format!("unsupported .npy version {v}")),
    };
    let header = b.get(start..start + len).ok_or("truncated .npy header")?;
    let header = String::from_utf8_lossy(header);
    let descr = npy_key(&header, "descr").ok_or("no 'descr' in the .npy header")?;
    let descr = descr.trim_matches(|c| c == '\'' || c == '"');
    let fortran = npy_key(&header, "fortran_order").is_some_and(|v| v.trim() == "True");
    let shape = npy_key(&header, "shape").ok_or("no 'shape' in the .npy header")?;
    let dims: Vec<usize> = shape
        .trim_matches(|c| c == '(' || c == ')')
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>().map_err(|_| format!("bad shape {shape}")))
        .collect::<std::result::Result<_, _>>()?;
    let data = &b[start + len..];
    let count: usize = dims.iter().product();
    let (big, kind) = match descr.as_bytes() {
        [o @ (b'<' | b'>' | b'|' | b'='), rest @ ..] => (*o == b'>', std::str::from_utf8(rest).unwrap_or("")),
        _ => (false, descr),
    };
    let size = match kind {
        "f4" => 4,
        "f8" => 8,
        "u1" => 1,
        k => return Err(format!("unsupported dtype {k:?} (expected float32, float64 or uint8)")),
    };
    if data.len() != count * size {
        return Err(format!(
            "holds {} data bytes; shape {dims:?} of {kind} needs {} (truncated?)",
            data.len(),
            count * size
        ));
    }
    let at = |i: usize| -> f64 {
        let s = &data[i * size..(i + 1) * size];
        match (size, big) {
            (4, false) => f32::from_le_bytes([s[0], s[1], s[2], s[3]]) as f64,
            (4, true) => f32::from_be_bytes([s[0], s[1], s[2], s[3]]) as f64,
            (8, false) => f64::from_le_bytes(s.try_into().unwrap_or([0; 8])),
            (8, true) => f64::from_be_bytes(s.try_into().unwrap_or([0; 8])),
            _ => s[0] as f64,
        }
    };
    channel_means(&dims, fortran, count, at)
}

/// The raw text of `key`'s value in a .npy header dict (`{'descr': '<f8', ...}`).
fn npy_key(header: &str, key: &str) -> Option<String> {
    let i = header.find(&format!("'{key}'")).or_else(|| header.find(&format!("\"{key}\"")))?;
    let rest = header[i + key.len() + 2..].trim_start().strip_prefix(':')?.trim_start();
    let end = match rest.chars().next()? {
        '(' => rest.find(')')? + 1,
        q @ ('\'' | '"') => rest[1..].find(q)? + 2,
        _ => rest.find([',', '}']).unwrap_or(rest.len()),
    };
    Some(rest[..end].to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn npy_header_values() {
        let h = "{'descr': '<f8', 'fortran_order': False, 'shape': (3, 256, 256), }";
        assert_eq!(npy_key(h, "descr").unwrap(), "'<f8'");
        assert_eq!(npy_key(h, "fortran_order").unwrap(), "False");
        assert_eq!(npy_key(h, "shape").unwrap(), "(3, 256, 256)");
    }

    #[test]
    fn channel_means_by_layout() {
        let v: Vec<f64> = (0..12).map(|i| i as f64).collect();
        // CHW (3, 2, 2): channel blocks of 4.
        assert_eq!(channel_means(&[3, 2, 2], false, 12, |i| v[i]).unwrap(), [1.5, 5.5, 9.5]);
        // HWC (2, 2, 3): interleaved.
        assert_eq!(channel_means(&[2, 2, 3], false, 12, |i| v[i]).unwrap(), [4.5, 5.5, 6.5]);
        assert_eq!(channel_means(&[1, 3], false, 3, |i| v[i]).unwrap(), [0.0, 1.0, 2.0]);
        assert!(channel_means(&[4, 3], false, 12, |i| v[i]).is_err());
    }
}
