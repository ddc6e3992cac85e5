//! Compressed image payloads (JPEG, PNG, any format the `image` crate reads) decoded
//! into RGB8 frames.

use std::io::Cursor;

use image::{ColorType, ImageDecoder, ImageFormat, ImageReader};

use super::{pixel_count, Frame};

/// Picks the decoder for a compressed image. The format string is free-form: "jpeg",
/// "png", or image_transport's "bgr8; jpeg compressed bgr8", "rgb8; compressed bgr8".
/// image_transport's "jpeg compressed bgr8" payloads are ordinary JPEGs (decoders output
/// RGB), so no channel swap is needed whatever the string says about bgr.
fn compressed_format(format: &str, data: &[u8]) -> Result<ImageFormat, String> {
    if format.to_ascii_lowercase().contains("compresseddepth") {
        return Err(format!("compressed depth images ({format:?}) are not supported"));
    }
    // The magic bytes are what the decoder will see, so they win over a mislabelled string.
    if let Ok(f @ (ImageFormat::Jpeg | ImageFormat::Png)) = image::guess_format(data) {
        return Ok(f);
    }
    // Unrecognised bytes in a named format: let that decoder say what is wrong with them.
    for token in format.split(|c: char| !c.is_ascii_alphanumeric()) {
        if token.eq_ignore_ascii_case("jpeg") || token.eq_ignore_ascii_case("jpg") {
            return Ok(ImageFormat::Jpeg);
        }
        if token.eq_ignore_ascii_case("png") {
            return Ok(ImageFormat::Png);
        }
    }
    Err(format!("unsupported compressed image format {format:?} (camal reads JPEG and PNG), and the data is neither"))
}

/// Decodes JPEG or PNG bytes into `frame` as RGB8, decoding straight into its buffer.
pub(crate) fn decode_compressed(format: &str, data: &[u8], frame: &mut Frame) -> Result<(), String> {
    let image_format = compressed_format(format, data)?;
    let label = if image_format == ImageFormat::Png { "png" } else { "jpeg" };
    let fail = |e: image::ImageError| format!("cannot decode {label}: {e}");
    if image_format == ImageFormat::Png {
        check_png_palette(data)?;
    }
    let mut decoder = ImageReader::with_format(Cursor::new(data), image_format).into_decoder().map_err(fail)?;
    // As image viewers do: a phone or camera JPEG stored sideways is shown upright.
    let orientation = decoder.orientation().unwrap_or(image::metadata::Orientation::NoTransforms);
    let (w, h) = decoder.dimensions();
    let (width, height) = (w as usize, h as usize);
    let pixels = pixel_count(width, height, || format!("{label} image"))?;
    // Each byte holds a bounded number of pixels: deflate expands at most 1032-fold and a
    // PNG pixel takes at least 1 bit; a JPEG codes each 8x8 block with at least 1 bit. A
    // header claiming more is corrupt: refusing it keeps a few bytes from allocating a
    // 2^28-pixel frame (the JPEG decoder pads missing scan data, so it would "decode").
    let per_byte = if image_format == ImageFormat::Png { 8 * 1032 } else { 64 * 8 };
    if pixels > data.len().saturating_mul(per_byte) {
        return Err(format!("{label} image is {width}x{height}, more pixels than its {} bytes can hold", data.len()));
    }
    let color = decoder.color_type();
    let total = usize::try_from(decoder.total_bytes()).map_err(|_| format!("{label} image is too large"))?;
    if total != pixels * usize::from(color.bytes_per_pixel()) {
        return Err(format!("{label} decoder reports an inconsistent size"));
    }
    // Decoding into the frame's own buffer and converting there avoids a second image.
    frame.rgb.resize(total.max(pixels * 3), 0);
    decoder.read_image(&mut frame.rgb[..total]).map_err(fail)?;
    to_rgb8_in_place(&mut frame.rgb, pixels, color)?;
    frame.rgb.truncate(pixels * 3);
    frame.width = width;
    frame.height = height;
    if orientation != image::metadata::Orientation::NoTransforms {
        let pixels = std::mem::take(&mut frame.rgb);
        let img = image::RgbImage::from_raw(w, h, pixels).ok_or("decoded size does not match the image")?;
        let mut img = image::DynamicImage::ImageRgb8(img);
        img.apply_orientation(orientation);
        let img = img.into_rgb8();
        (frame.width, frame.height) = (img.width() as usize, img.height() as usize);
        frame.rgb = img.into_raw();
    }
    // The JPEG decoder fills what is missing with grey rather than failing: a file cut
    // short would silently become a different image.
    if image_format == ImageFormat::Jpeg && !data[data.len().saturating_sub(32)..].windows(2).any(|w| w == [0xFF, 0xD9])
    {
        frame.warning =
            Some("JPEG data is cut short (no end-of-image marker): the missing part decodes as grey".into());
    }
    Ok(())
}

/// png 0.18.1 panics expanding an indexed image whose PLTE chunk length is not a multiple
/// of 3 (image-rs/image-png#694, fixed upstream after that release). Such a palette is
/// invalid anyway, so it is refused here, before the decoder sees it.
fn check_png_palette(data: &[u8]) -> Result<(), String> {
    // After the 8-byte signature, chunks of length (4), type (4), data, CRC (4).
    let mut rest = data.get(8..).unwrap_or_default();
    while let Some((&[a, b, c, d], tail)) = rest.split_first_chunk::<4>() {
        let len = u32::from_be_bytes([a, b, c, d]) as usize;
        if tail.starts_with(b"PLTE") && len % 3 != 0 {
            return Err(format!("cannot decode png: PLTE chunk of {len} bytes is not a list of RGB triples"));
        }
        // A truncated chunk ends the walk; the decoder reports it.
        let Some(next) = len.checked_add(8).and_then(|n| tail.get(n..)) else { break };
        rest = next;
    }
    Ok(())
}

/// Rewrites `pixels` pixels of `color` at the start of `buf` as RGB8, in place.
/// `buf` holds at least `pixels * max(3, bytes per pixel)` bytes. Layouts narrower than
/// RGB8 expand from the end backwards and wider ones shrink from the front, so each
/// pixel is read before anything overwrites it. 16-bit samples are native-endian.
pub(super) fn to_rgb8_in_place(buf: &mut [u8], pixels: usize, color: ColorType) -> Result<(), String> {
    let hi16 = |b: &[u8], i: usize| (u16::from_ne_bytes([b[i], b[i + 1]]) >> 8) as u8;
    let f32_8 = |b: &[u8], i: usize| {
        let v = f32::from_ne_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
        // NaN becomes 0 through the saturating cast.
        (v.clamp(0.0, 1.0) * 255.0).round() as u8
    };
    match color {
        ColorType::Rgb8 => {}
        ColorType::L8 => {
            for i in (0..pixels).rev() {
                let v = buf[i];
                buf[3 * i..3 * i + 3].fill(v);
            }
        }
        ColorType::La8 => {
            for i in (0..pixels).rev() {
                let v = buf[2 * i];
                buf[3 * i..3 * i + 3].fill(v);
            }
        }
        ColorType::L16 => {
            for i in (0..pixels).rev() {
                let v = hi16(buf, 2 * i);
                buf[3 * i..3 * i + 3].fill(v);
            }
        }
        ColorType::Rgba8 => {
            for i in 0..pixels {
                buf.copy_within(4 * i..4 * i + 3, 3 * i);
            }
        }
        ColorType::La16 => {
            for i in 0..pixels {
                let v = hi16(buf, 4 * i);
                buf[3 * i..3 * i + 3].fill(v);
            }
        }
        ColorType::Rgb16 | ColorType::Rgba16 => {
            let bpp = usize::from(color.bytes_per_pixel());
            for i in 0..pixels {
                let rgb = [hi16(buf, bpp * i), hi16(buf, bpp * i + 2), hi16(buf, bpp * i + 4)];
                buf[3 * i..3 * i + 3].copy_from_slice(&rgb);
            }
        }
        ColorType::Rgb32F | ColorType::Rgba32F => {
            let bpp = usize::from(color.bytes_per_pixel());
            for i in 0..pixels {
                let rgb = [f32_8(buf, bpp * i), f32_8(buf, bpp * i + 4), f32_8(buf, bpp * i + 8)];
                buf[3 * i..3 * i + 3].copy_from_slice(&rgb);
            }
        }
        other => return Err(format!("unsupported decoded colour type {other:?}")),
    }
    Ok(())
}
