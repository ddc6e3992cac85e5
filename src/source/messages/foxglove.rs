//! Foxglove's protobuf schemas (foxglove-sdk `schemas/proto/foxglove/*.proto`), as prost
//! structs. Field numbers are the schema's, not in declaration order.

/// `google.protobuf.Timestamp`.
#[derive(Clone, Copy, PartialEq, prost::Message)]
pub struct Timestamp {
    /// Seconds since the Unix epoch.
    #[prost(int64, tag = "1")]
    pub seconds: i64,
    /// Nanoseconds within the second.
    #[prost(int32, tag = "2")]
    pub nanos: i32,
}

/// `foxglove.RawImage`.
#[derive(Clone, PartialEq, prost::Message)]
pub struct RawImage {
    /// Timestamp of the image.
    #[prost(message, optional, tag = "1")]
    pub timestamp: Option<Timestamp>,
    /// Camera frame of reference.
    #[prost(string, tag = "7")]
    pub frame_id: String,
    /// Width in pixels.
    #[prost(fixed32, tag = "2")]
    pub width: u32,
    /// Height in pixels.
    #[prost(fixed32, tag = "3")]
    pub height: u32,
    /// Pixel encoding, e.g. `rgb8`, `mono16` (16-bit encodings are little-endian).
    #[prost(string, tag = "4")]
    pub encoding: String,
    /// Bytes per row, padding included.
    #[prost(fixed32, tag = "5")]
    pub step: u32,
    /// The pixels.
    #[prost(bytes = "vec", tag = "6")]
    pub data: Vec<u8>,
}

/// `foxglove.CompressedImage` (its lineage fields 100 and 101 are skipped as unknown).
#[derive(Clone, PartialEq, prost::Message)]
pub struct CompressedImage {
    /// Timestamp of the image.
    #[prost(message, optional, tag = "1")]
    pub timestamp: Option<Timestamp>,
    /// Camera frame of reference.
    #[prost(string, tag = "4")]
    pub frame_id: String,
    /// The compressed image file.
    #[prost(bytes = "vec", tag = "2")]
    pub data: Vec<u8>,
    /// Image format, e.g. `jpeg`, `png`.
    #[prost(string, tag = "3")]
    pub format: String,
}
