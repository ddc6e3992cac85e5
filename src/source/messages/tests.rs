//! The message decoders' unit tests.
use super::*;
use image::ColorType;

#[test]
fn every_encoding_name_parses_to_its_layout() {
    for &(name, pixel) in ENCODINGS {
        assert_eq!(Pixel::parse(name.as_bytes()), Some(pixel));
        assert_eq!(Pixel::parse(name.to_ascii_uppercase().as_bytes()), Some(pixel));
    }
    assert_eq!(Pixel::parse(b"bayer_rggb8"), None);
    assert_eq!(Pixel::parse(b""), None);
}

#[test]
fn in_place_conversion_matches_per_pixel_expectation() {
    // Two pixels of every colour type, checked against the obvious conversion.
    let pixels = 2;
    let cases: Vec<(ColorType, Vec<u8>, [u8; 6])> = vec![
        (ColorType::L8, vec![10, 200], [10, 10, 10, 200, 200, 200]),
        (ColorType::La8, vec![10, 1, 200, 2], [10, 10, 10, 200, 200, 200]),
        (ColorType::Rgba8, vec![1, 2, 3, 9, 4, 5, 6, 9], [1, 2, 3, 4, 5, 6]),
        (
            ColorType::L16,
            [0x1234u16, 0xff00].iter().flat_map(|v| v.to_ne_bytes()).collect(),
            [0x12, 0x12, 0x12, 0xff, 0xff, 0xff],
        ),
        (
            ColorType::Rgb16,
            [0x0100u16, 0x0200, 0x0300, 0x0400, 0x0500, 0x0600].iter().flat_map(|v| v.to_ne_bytes()).collect(),
            [1, 2, 3, 4, 5, 6],
        ),
        (
            ColorType::Rgba32F,
            [0.0f32, 1.0, 0.5, 1.0, 2.0, -1.0, f32::NAN, 1.0].iter().flat_map(|v| v.to_ne_bytes()).collect(),
            [0, 255, 128, 255, 0, 0],
        ),
    ];
    for (color, src, want) in cases {
        let mut buf = src.clone();
        buf.resize(buf.len().max(pixels * 3), 0);
        to_rgb8_in_place(&mut buf, pixels, color).unwrap();
        assert_eq!(&buf[..6], &want, "{color:?}");
    }
}

#[test]
fn yuv_reference_colours() {
    let mut out = [0u8; 6];
    yuv_pair(235, 16, 128, 128, &mut out);
    assert_eq!(out, [255, 255, 255, 0, 0, 0]);
    // BT.601 studio-range red is Y 81, Cb 90, Cr 240.
    yuv_pair(81, 81, 90, 240, &mut out);
    for (o, w) in out.iter().zip([255u8, 0, 0, 255, 0, 0]) {
        assert!(o.abs_diff(w) <= 2, "{out:?}");
    }
}

#[test]
fn the_listed_image_schemas_are_exactly_those_classify_reads() {
    let encodings = [("ros2msg", "cdr"), ("ros1msg", "ros1"), ("protobuf", "protobuf"), ("jsonschema", "json")];
    let read = |name: &str| encodings.iter().any(|(s, m)| classify(name, s, m).is_some());
    for name in IMAGE_SCHEMAS {
        assert!(read(name), "{name} is listed but not read");
    }
    for name in ["sensor_msgs/msg/PointCloud2", "foxglove.LocationFix", "std_msgs/String", "sensor_msgs/msg/image"] {
        assert!(!read(name), "{name} is read but not listed");
    }
}
