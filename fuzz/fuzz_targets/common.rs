// Shared by the fuzz targets (included with `#[path]`, not a module of its own crate).

use camal::source::messages::{decode, ImageKind};
use camal::source::Frame;
use std::cell::RefCell;

thread_local! {
    // One frame for the whole run, as a decode worker keeps one: its buffer keeps the
    // capacity (and stale pixels) of earlier inputs, which decoding must cope with.
    static FRAME: RefCell<Frame> = RefCell::new(Frame::default());
}

/// Decodes into the reused frame and checks what `decode` promises on success: a
/// non-empty `width x height` frame of exactly `width * height * 3` RGB bytes.
pub fn decode_and_check(kind: ImageKind, message: &[u8]) {
    FRAME.with_borrow_mut(|frame| {
        if decode(kind, message, frame).is_ok() {
            assert!(frame.width > 0 && frame.height > 0, "{kind:?}: empty {}x{} frame", frame.width, frame.height);
            assert_eq!(
                Some(frame.rgb.len()),
                frame.width.checked_mul(frame.height).and_then(|n| n.checked_mul(3)),
                "{kind:?}: {}x{} frame has {} bytes",
                frame.width,
                frame.height,
                frame.rgb.len()
            );
        }
    });
}
