//! The structured input of the `cdr_image` target and the CDR message built from it;
//! shared (by `#[path]`) with examples/gen_seeds.rs, which searches for seed inputs.

use std::sync::OnceLock;

use arbitrary::Arbitrary;

/// Generated data is cut at this size so that one input costs about a millisecond: larger
/// sizes reach the same checks (a size that needs more is given the raw pattern instead).
const MAX_DATA: usize = 1 << 18;

#[derive(Arbitrary, Debug)]
pub struct Input {
    big_endian: bool,
    /// Encapsulation 0x0006/0x0007 (plain CDR2) instead of 0x0000/0x0001.
    cdr2: bool,
    /// The encapsulation options, which readers ignore.
    options: [u8; 2],
    sec: u32,
    nanosec: u32,
    frame_id: Text,
    pub body: Body,
}

/// A CDR string: counted with a terminating NUL, or (malformed but seen) without.
#[derive(Arbitrary, Debug)]
pub struct Text {
    bytes: Vec<u8>,
    no_nul: bool,
}

#[derive(Arbitrary, Debug)]
pub enum Body {
    Image(Image),
    Compressed(Compressed),
}

#[derive(Arbitrary, Debug)]
pub struct Image {
    height: Dim,
    width: Dim,
    encoding: Enc,
    is_bigendian: u8,
    step: Step,
    data: Data,
}

/// Sizes mostly small enough to decode, sometimes anything.
#[derive(Arbitrary, Debug, Clone, Copy)]
pub enum Dim {
    Small(u8),
    Medium(u16),
    Any(u32),
}

impl Dim {
    fn get(self) -> u32 {
        match self {
            Dim::Small(v) => v.into(),
            Dim::Medium(v) => v.into(),
            Dim::Any(v) => v,
        }
    }
}

/// The encoding names camal knows, with their bytes per pixel, and some it does not.
const ENCODINGS: &[(&str, usize)] = &[
    ("rgb8", 3),
    ("bgr8", 3),
    ("8UC3", 3),
    ("rgba8", 4),
    ("bgra8", 4),
    ("8UC4", 4),
    ("mono8", 1),
    ("8UC1", 1),
    ("mono16", 2),
    ("16UC1", 2),
    ("rgb16", 6),
    ("bgr16", 6),
    ("16UC3", 6),
    ("rgba16", 8),
    ("bgra16", 8),
    ("16UC4", 8),
    ("uyvy", 2),
    ("yuv422", 2),
    ("yuyv", 2),
    ("yuv422_yuy2", 2),
    ("bayer_rggb8", 1),
    ("32FC1", 4),
];

#[derive(Arbitrary, Debug)]
pub enum Enc {
    /// A name from the table, each letter's case flipped where `case` has a 1 bit.
    Known {
        index: u8,
        case: u16,
    },
    Other(Vec<u8>),
}

impl Enc {
    fn bytes_and_bpp(&self) -> (Vec<u8>, usize) {
        match self {
            Enc::Known { index, case } => {
                let (name, bpp) = ENCODINGS[usize::from(*index) % ENCODINGS.len()];
                let mut bytes = name.as_bytes().to_vec();
                for (i, b) in bytes.iter_mut().enumerate() {
                    if (case >> (i % 16)) & 1 == 1 {
                        *b = if b.is_ascii_lowercase() { b.to_ascii_uppercase() } else { b.to_ascii_lowercase() };
                    }
                }
                (bytes, bpp)
            }
            Enc::Other(bytes) => (bytes.clone(), 1),
        }
    }
}

#[derive(Arbitrary, Debug)]
pub enum Step {
    /// width * bytes per pixel.
    Exact,
    /// Plus this much row padding.
    Padded(u8),
    Any(u32),
}

/// Pixel bytes: the exact size the header implies (pattern repeated), that size off by
/// `delta` bytes, or whatever the fuzzer gives.
#[derive(Arbitrary, Debug)]
pub enum Data {
    Exact(Vec<u8>),
    Near { pattern: Vec<u8>, delta: i16 },
    Raw(Vec<u8>),
}

/// `pattern` repeated to `len` bytes (zeros if empty); None past MAX_DATA.
fn filled(pattern: &[u8], len: usize) -> Option<Vec<u8>> {
    if len > MAX_DATA {
        return None;
    }
    Some(if pattern.is_empty() { vec![0; len] } else { pattern.iter().copied().cycle().take(len).collect() })
}

fn sized(data: &Data, needed: Option<usize>) -> Vec<u8> {
    let (pattern, len) = match data {
        Data::Raw(bytes) => return bytes.clone(),
        Data::Exact(pattern) => (pattern, needed),
        Data::Near { pattern, delta } => (pattern, needed.and_then(|n| n.checked_add_signed((*delta).into()))),
    };
    len.and_then(|len| filled(pattern, len)).unwrap_or_else(|| pattern.clone())
}

#[derive(Arbitrary, Debug)]
pub struct Compressed {
    format: Format,
    payload: Payload,
}

#[derive(Arbitrary, Debug)]
pub enum Format {
    Jpeg,
    Png,
    /// image_transport's spelling.
    Transport,
    CompressedDepth,
    Other(Vec<u8>),
}

impl Format {
    fn bytes(&self) -> Vec<u8> {
        match self {
            Format::Jpeg => b"jpeg".to_vec(),
            Format::Png => b"png".to_vec(),
            Format::Transport => b"bgr8; jpeg compressed bgr8".to_vec(),
            Format::CompressedDepth => b"16UC1; compressedDepth png".to_vec(),
            Format::Other(bytes) => bytes.clone(),
        }
    }
}

#[derive(Arbitrary, Debug)]
pub enum Payload {
    Raw(Vec<u8>),
    Png(Png),
    Jpeg(Jpeg),
}

#[derive(Arbitrary, Debug)]
pub struct Png {
    width: Dim,
    height: Dim,
    bit_depth: u8,
    color_type: u8,
    interlace: u8,
    /// PLTE contents, written when not empty.
    palette: Vec<u8>,
    /// Filtered scanlines, zlib-wrapped in stored blocks.
    scanlines: Data,
}

/// A small real JPEG with its SOF0 height and width replaced, and optionally its
/// entropy-coded scan replaced.
#[derive(Arbitrary, Debug)]
pub struct Jpeg {
    width: u16,
    height: u16,
    scan: Option<Vec<u8>>,
}

/// Writes CDR the way a ROS 2 publisher does: primitives aligned from the end of the
/// 4-byte encapsulation header.
pub struct Cdr {
    pub buf: Vec<u8>,
    pub big: bool,
}

impl Cdr {
    pub fn u32(&mut self, v: u32) {
        while !(self.buf.len() - 4).is_multiple_of(4) {
            self.buf.push(0);
        }
        self.buf.extend(if self.big { v.to_be_bytes() } else { v.to_le_bytes() });
    }
    pub fn bytes(&mut self, b: &[u8]) {
        self.u32(b.len() as u32);
        self.buf.extend(b);
    }
    pub fn string(&mut self, s: &[u8], nul: bool) {
        if nul {
            self.u32(s.len() as u32 + 1);
            self.buf.extend(s);
            self.buf.push(0);
        } else {
            self.bytes(s);
        }
    }
}

impl Input {
    /// The encoding name or payload kind, for picking varied seeds.
    #[allow(dead_code)]
    pub fn class(&self) -> String {
        match &self.body {
            Body::Image(image) => String::from_utf8_lossy(&image.encoding.bytes_and_bpp().0).to_ascii_lowercase(),
            Body::Compressed(c) => match c.payload {
                Payload::Raw(_) => "raw".into(),
                Payload::Png(_) => "png".into(),
                Payload::Jpeg(_) => "jpeg".into(),
            },
        }
    }
}

pub fn cdr(input: &Input) -> Vec<u8> {
    let kind = if input.big_endian { 0 } else { 1 } + if input.cdr2 { 6 } else { 0 };
    let mut w = Cdr { buf: vec![0, kind, input.options[0], input.options[1]], big: input.big_endian };
    w.u32(input.sec);
    w.u32(input.nanosec);
    w.string(&input.frame_id.bytes, !input.frame_id.no_nul);
    match &input.body {
        Body::Image(image) => {
            let (height, width) = (image.height.get(), image.width.get());
            let (encoding, bpp) = image.encoding.bytes_and_bpp();
            let row = (width as usize).checked_mul(bpp);
            let step = match image.step {
                Step::Exact => row.and_then(|r| u32::try_from(r).ok()).unwrap_or(u32::MAX),
                Step::Padded(p) => row.and_then(|r| u32::try_from(r + usize::from(p)).ok()).unwrap_or(u32::MAX),
                Step::Any(s) => s,
            };
            let needed =
                (step as usize).checked_mul((height as usize).saturating_sub(1)).and_then(|n| n.checked_add(row?));
            w.u32(height);
            w.u32(width);
            w.string(&encoding, true);
            w.buf.push(image.is_bigendian);
            w.u32(step);
            w.bytes(&sized(&image.data, needed));
        }
        Body::Compressed(c) => {
            w.string(&c.format.bytes(), true);
            let payload = match &c.payload {
                Payload::Raw(bytes) => bytes.clone(),
                Payload::Png(png) => png_file(png),
                Payload::Jpeg(jpeg) => jpeg_file(jpeg),
            };
            w.bytes(&payload);
        }
    }
    w.buf
}

const CRC_TABLE: [u32; 256] = {
    let mut table = [0u32; 256];
    let mut i = 0;
    while i < 256 {
        let mut c = i as u32;
        let mut k = 0;
        while k < 8 {
            c = if c & 1 == 1 { (c >> 1) ^ 0xEDB8_8320 } else { c >> 1 };
            k += 1;
        }
        table[i] = c;
        i += 1;
    }
    table
};

fn crc32(bytes: &[u8]) -> u32 {
    !bytes.iter().fold(!0u32, |crc, &b| CRC_TABLE[((crc ^ u32::from(b)) & 0xFF) as usize] ^ (crc >> 8))
}

fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
    out.extend((data.len() as u32).to_be_bytes());
    let start = out.len();
    out.extend(kind);
    out.extend(data);
    let crc = crc32(&out[start..]);
    out.extend(crc.to_be_bytes());
}

/// zlib stream of stored (uncompressed) deflate blocks.
fn zlib_stored(data: &[u8]) -> Vec<u8> {
    let mut out = vec![0x78, 0x01];
    let mut blocks = data.chunks(0xFFFF).peekable();
    if blocks.peek().is_none() {
        out.extend([1, 0, 0, 0xFF, 0xFF]);
    }
    while let Some(block) = blocks.next() {
        out.push(u8::from(blocks.peek().is_none()));
        let n = block.len() as u16;
        out.extend(n.to_le_bytes());
        out.extend((!n).to_le_bytes());
        out.extend(block);
    }
    let (mut a, mut b) = (1u32, 0u32);
    for &byte in data {
        a = (a + u32::from(byte)) % 65521;
        b = (b + a) % 65521;
    }
    out.extend(((b << 16) | a).to_be_bytes());
    out
}

fn png_file(png: &Png) -> Vec<u8> {
    let (width, height) = (png.width.get(), png.height.get());
    // Mostly valid depth and colour type combinations; anything now and then.
    const DEPTHS: [u8; 5] = [1, 2, 4, 8, 16];
    const COLORS: [u8; 5] = [0, 2, 3, 4, 6];
    let depth = if png.bit_depth >= 250 { png.bit_depth } else { DEPTHS[usize::from(png.bit_depth) % 5] };
    let color = if png.color_type >= 250 { png.color_type } else { COLORS[usize::from(png.color_type) % 5] };
    let channels = match color {
        2 => 3,
        4 => 2,
        6 => 4,
        _ => 1,
    };
    // Scanline bytes of a non-interlaced image, each row with its filter byte.
    let needed = (width as usize)
        .checked_mul(channels * usize::from(depth))
        .map(|bits| bits.div_ceil(8) + 1)
        .and_then(|row| row.checked_mul(height as usize));
    let mut ihdr = Vec::with_capacity(13);
    ihdr.extend(width.to_be_bytes());
    ihdr.extend(height.to_be_bytes());
    ihdr.extend([depth, color, 0, 0, png.interlace % 2]);
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    chunk(&mut out, b"IHDR", &ihdr);
    if !png.palette.is_empty() {
        chunk(&mut out, b"PLTE", &png.palette);
    }
    let scanlines = sized(&png.scanlines, needed);
    chunk(&mut out, b"IDAT", &zlib_stored(&scanlines));
    chunk(&mut out, b"IEND", &[]);
    out
}

/// A 16x16 colour JPEG, and where its SOF0 frame size and its scan data lie.
fn base_jpeg() -> &'static (Vec<u8>, usize, usize) {
    static JPEG: OnceLock<(Vec<u8>, usize, usize)> = OnceLock::new();
    JPEG.get_or_init(|| {
        let rgb: Vec<u8> = (0..16 * 16 * 3).map(|i| (i * 7 % 251) as u8).collect();
        let img = image::RgbImage::from_raw(16, 16, rgb).unwrap();
        let mut out = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90).encode_image(&img).unwrap();
        let sof = out.windows(2).position(|w| w == [0xFF, 0xC0]).expect("baseline JPEG has SOF0");
        let sos = out.windows(2).position(|w| w == [0xFF, 0xDA]).expect("JPEG has SOS");
        let sos_len = usize::from(u16::from_be_bytes([out[sos + 2], out[sos + 3]]));
        (out, sof, sos + 2 + sos_len)
    })
}

fn jpeg_file(jpeg: &Jpeg) -> Vec<u8> {
    let (base, sof, scan) = base_jpeg();
    let mut out = base.clone();
    // SOF0: marker, length (2), precision (1), height (2), width (2).
    out[sof + 5..sof + 7].copy_from_slice(&jpeg.height.to_be_bytes());
    out[sof + 7..sof + 9].copy_from_slice(&jpeg.width.to_be_bytes());
    if let Some(data) = &jpeg.scan {
        out.truncate(*scan);
        out.extend(data);
        out.extend([0xFF, 0xD9]);
    }
    out
}
