//! Compressed image payloads (JPEG, PNG, any format the `image` crate reads) decoded
//! into RGB8 frames.

use std::io::Cursor;

use image::{ColorType, ImageDecoder, ImageFormat, ImageReader};

use super::{pixel_count, Frame};
use crate::source::fit::{self, Fit};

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

/// Decodes JPEG or PNG bytes into `frame` as RGB8, reduced towards `fit` where the image
/// is more than twice it (see [`fit`]); `frame.source_width` and `source_height` keep
/// the image's own size.
pub(crate) fn decode_compressed(format: &str, data: &[u8], frame: &mut Frame, fit: Option<Fit>) -> Result<(), String> {
    if let Some(fit) = fit {
        if jpeg_scaled(format, data, frame, fit)? {
            return Ok(());
        }
    }
    decode_full(format, data, frame)?;
    (frame.source_width, frame.source_height) = (frame.width, frame.height);
    if let Some(fit) = fit {
        (frame.width, frame.height) = fit::reduce_rgb(&mut frame.rgb, (frame.width, frame.height), fit)?;
    }
    Ok(())
}

/// A JPEG large enough to decode at a DCT scale, decoded so and reduced into `frame`;
/// false for any other image, and for a JPEG that libjpeg-turbo finds damaged (decoded
/// as a small one, it gets the same error or warning as before).
fn jpeg_scaled(format: &str, data: &[u8], frame: &mut Frame, fit: Fit) -> Result<bool, String> {
    if compressed_format(format, data)? != ImageFormat::Jpeg {
        return Ok(false);
    }
    // Most frames are small: a look at the header, allocating nothing, sends them on to
    // the full decode, before the image decoder's setup (which copies the data) is paid.
    let Some((w0, h0)) = fit::jpeg_size(data) else { return Ok(false) };
    if !fit.reduces(w0, h0) && !fit.reduces(h0, w0) {
        return Ok(false);
    }
    // The header again: the EXIF orientation that says which way is up.
    let Ok(mut decoder) = ImageReader::with_format(Cursor::new(data), ImageFormat::Jpeg).into_decoder() else {
        return Ok(false);
    };
    let orientation = decoder.orientation().unwrap_or(image::metadata::Orientation::NoTransforms);
    let (w, h) = decoder.dimensions();
    let (w, h) = (w as usize, h as usize);
    let pixels = pixel_count(w, h, || "jpeg image".into())?;
    if pixels > data.len().saturating_mul(64 * 8) {
        return Ok(false);
    }
    let turned = matches!(
        orientation,
        image::metadata::Orientation::Rotate90
            | image::metadata::Orientation::Rotate270
            | image::metadata::Orientation::Rotate90FlipH
            | image::metadata::Orientation::Rotate270FlipH
    );
    let upright = if turned { (h, w) } else { (w, h) };
    let denominator = fit.jpeg_denominator(upright.0, upright.1);
    if denominator == 1 || !fit.reduces(upright.0, upright.1) {
        return Ok(false);
    }
    let target = fit.target(upright.0, upright.1);
    let reduced = fit::with_scratch(|scratch| -> Result<bool, String> {
        let Ok((sw, sh)) = fit::jpeg_scaled(data, denominator, scratch) else { return Ok(false) };
        // The last column and row of a DCT-scaled decode stand for the source's remainder
        // (1921 = 4 x 480 + 1: column 480 is a quarter wide), so the area filter reads the
        // decoded image up to w / d, not to its last whole pixel.
        let d = denominator as f64;
        let mut crop = [0.0, 0.0, w as f64 / d, h as f64 / d];
        let (mut sw, mut sh) = (sw, sh);
        if orientation != image::metadata::Orientation::NoTransforms {
            let img = image::RgbImage::from_raw(sw as u32, sh as u32, std::mem::take(scratch))
                .ok_or("decoded size does not match the image")?;
            let mut img = image::DynamicImage::ImageRgb8(img);
            img.apply_orientation(orientation);
            let img = img.into_rgb8();
            crop = oriented_crop(orientation, (sw as f64, sh as f64), crop);
            (sw, sh) = (img.width() as usize, img.height() as usize);
            *scratch = img.into_raw();
        }
        let whole = crop == [0.0, 0.0, sw as f64, sh as f64];
        if target == (sw, sh) && whole {
            frame.rgb.clear();
            frame.rgb.extend_from_slice(&scratch[..sw * sh * 3]);
        } else {
            let pixel = fast_image_resize::PixelType::U8x3;
            fit::area_of(&scratch[..sw * sh * 3], (sw, sh), Some(crop), pixel, target, &mut frame.rgb)?;
        }
        Ok(true)
    })?;
    if !reduced {
        return Ok(false);
    }
    let (tw, th) = target;
    (frame.width, frame.height) = (tw, th);
    (frame.source_width, frame.source_height) = upright;
    cut_short_warning(data, frame);
    Ok(true)
}

/// Where the part `[left, top, width, height]` of a `w x h` image lies once the image is
/// turned as `orientation` says: the corners' images, ordered.
fn oriented_crop(orientation: image::metadata::Orientation, (w, h): (f64, f64), crop: [f64; 4]) -> [f64; 4] {
    use image::metadata::Orientation as O;
    let turn = |(x, y): (f64, f64)| match orientation {
        O::NoTransforms => (x, y),
        O::FlipHorizontal => (w - x, y),
        O::FlipVertical => (x, h - y),
        O::Rotate180 => (w - x, h - y),
        O::Rotate90 => (h - y, x),
        O::Rotate270 => (y, w - x),
        O::Rotate90FlipH => (y, x),
        O::Rotate270FlipH => (h - y, w - x),
    };
    let [left, top, width, height] = crop;
    let (a, b) = (turn((left, top)), turn((left + width, top + height)));
    [a.0.min(b.0), a.1.min(b.1), (a.0 - b.0).abs(), (a.1 - b.1).abs()]
}

/// The JPEG decoders fill what is missing with grey rather than failing: a file cut
/// short would silently become a different image.
fn cut_short_warning(data: &[u8], frame: &mut Frame) {
    if !data[data.len().saturating_sub(32)..].windows(2).any(|w| w == [0xFF, 0xD9]) {
        frame.warning =
            Some("JPEG data is cut short (no end-of-image marker): the missing part decodes as grey".into());
    }
}

/// Decodes JPEG or PNG bytes into `frame` as RGB8 at full size, decoding straight into
/// its buffer.
fn decode_full(format: &str, data: &[u8], frame: &mut Frame) -> Result<(), String> {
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
    if image_format == ImageFormat::Jpeg {
        cut_short_warning(data, frame);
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
