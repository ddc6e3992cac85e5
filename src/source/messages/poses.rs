//! Position messages as drive logs carry them: GNSS fixes (`sensor_msgs/NavSatFix`,
//! `foxglove.LocationFix`) and poses (`nav_msgs/Odometry`, `geometry_msgs/PoseStamped`,
//! `geometry_msgs/PoseWithCovarianceStamped`, `foxglove.PoseInFrame`), in ROS 2 CDR,
//! ROS 1, Foxglove protobuf and JSON, decoded into [`Reading`]s.
//!
//! As for images, every length is checked: a bad message is an `Err` with the reason.

use std::borrow::Cow;

use prost::Message as _;
use serde::Deserialize;

use super::{stamp_ns, Encoding, JsonTime, Reader};

/// The position message types camal reads, as logs name them (ROS 2, then ROS 1 and
/// Foxglove spellings).
pub const POSE_SCHEMAS: [&str; 6] = [
    "sensor_msgs/msg/NavSatFix",
    "nav_msgs/msg/Odometry",
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
    "foxglove.LocationFix",
    "foxglove.PoseInFrame",
];

/// Which message a position channel carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PoseType {
    NavSatFix,
    Odometry,
    PoseStamped,
    PoseWithCovarianceStamped,
    LocationFix,
    PoseInFrame,
}

/// How a position channel is serialized.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wire {
    Cdr,
    Ros1,
    Foxglove(Encoding),
}

/// A position channel's message type and serialization.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PoseKind {
    pub message: PoseType,
    pub wire: Wire,
}

impl PoseKind {
    /// The message type's name, for messages.
    pub fn name(self) -> &'static str {
        match self.message {
            PoseType::NavSatFix => "sensor_msgs/NavSatFix",
            PoseType::Odometry => "nav_msgs/Odometry",
            PoseType::PoseStamped => "geometry_msgs/PoseStamped",
            PoseType::PoseWithCovarianceStamped => "geometry_msgs/PoseWithCovarianceStamped",
            PoseType::LocationFix => "foxglove.LocationFix",
            PoseType::PoseInFrame => "foxglove.PoseInFrame",
        }
    }

    /// Whether its positions are latitude and longitude.
    pub fn geodetic(self) -> bool {
        matches!(self.message, PoseType::NavSatFix | PoseType::LocationFix)
    }
}

/// Classifies a channel as a position channel camal reads; None if it is not one.
pub fn classify_pose(schema_name: &str, schema_encoding: &str, message_encoding: &str) -> Option<PoseKind> {
    let ros = |name: &str| {
        // ROS 2 writers spell the type with or without its `msg/`.
        let name = name.replace("/msg/", "/");
        match name.as_str() {
            "sensor_msgs/NavSatFix" => Some(PoseType::NavSatFix),
            "nav_msgs/Odometry" => Some(PoseType::Odometry),
            "geometry_msgs/PoseStamped" => Some(PoseType::PoseStamped),
            "geometry_msgs/PoseWithCovarianceStamped" => Some(PoseType::PoseWithCovarianceStamped),
            _ => None,
        }
    };
    let foxglove = |name: &str| match name {
        "foxglove.LocationFix" => Some(PoseType::LocationFix),
        "foxglove.PoseInFrame" => Some(PoseType::PoseInFrame),
        _ => None,
    };
    let (message, wire) = match (schema_encoding, message_encoding) {
        ("ros2msg", "cdr") => (ros(schema_name)?, Wire::Cdr),
        ("ros1msg", "ros1") => (ros(schema_name)?, Wire::Ros1),
        ("protobuf", "protobuf") => (foxglove(schema_name)?, Wire::Foxglove(Encoding::Protobuf)),
        ("jsonschema", "json") => (foxglove(schema_name)?, Wire::Foxglove(Encoding::Json)),
        _ => return None,
    };
    Some(PoseKind { message, wire })
}

/// What one position message says.
#[derive(Debug, Clone, PartialEq)]
pub struct Reading {
    /// The message's own stamp (None: unset, use the log time).
    pub stamp_ns: Option<i64>,
    pub frame_id: String,
    pub at: Place,
}

/// A position as a message gives it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Place {
    /// Degrees and metres (WGS 84).
    Geodetic { latitude: f64, longitude: f64, altitude: f64 },
    /// Metres in the message's frame, with the heading (radians from +x towards +y)
    /// when the message has an orientation.
    Local { x: f64, y: f64, z: f64, yaw: Option<f64> },
    /// A GNSS receiver that had no fix (NavSatFix status NO_FIX).
    NoFix,
}

/// Decodes one position message.
pub fn decode_pose(kind: PoseKind, data: &[u8]) -> Result<Reading, String> {
    match kind.wire {
        Wire::Cdr => ros(kind.message, Reader::cdr(data)?, false),
        Wire::Ros1 => ros(kind.message, Reader::ros1(data), true),
        Wire::Foxglove(Encoding::Protobuf) => foxglove_proto(kind.message, data),
        Wire::Foxglove(Encoding::Json) => foxglove_json(kind.message, data),
    }
}

/// Heading about +z of a quaternion; None for the all-zero quaternion of an unset
/// orientation.
fn yaw(x: f64, y: f64, z: f64, w: f64) -> Option<f64> {
    let norm = x * x + y * y + z * z + w * w;
    if norm.is_nan() || norm <= 1e-12 || norm.is_infinite() {
        return None;
    }
    Some((2.0 * (w * z + x * y)).atan2(norm - 2.0 * (y * y + z * z)))
}

fn ros(message: PoseType, mut r: Reader<'_>, ros1: bool) -> Result<Reading, String> {
    if ros1 {
        r.u32("header.seq")?;
    }
    let sec = r.u32("header.stamp.sec")?;
    let nsec = r.u32("header.stamp.nanosec")?;
    // ROS 2 stamps seconds as int32, ROS 1 as uint32.
    let sec = if ros1 { i64::from(sec) } else { i64::from(sec as i32) };
    let stamp_ns = stamp_ns(sec, i64::from(nsec))?;
    let frame_id = String::from_utf8_lossy(r.string("header.frame_id")?).into_owned();
    let at = match message {
        PoseType::NavSatFix => {
            let status = r.i8("status.status")?;
            r.u16("status.service")?;
            let latitude = r.f64("latitude")?;
            let longitude = r.f64("longitude")?;
            let altitude = r.f64("altitude")?;
            if status < 0 {
                Place::NoFix
            } else {
                Place::Geodetic { latitude, longitude, altitude }
            }
        }
        _ => {
            if message == PoseType::Odometry {
                r.string("child_frame_id")?;
            }
            let [x, y, z] = [r.f64("pose.position.x")?, r.f64("pose.position.y")?, r.f64("pose.position.z")?];
            let q = [
                r.f64("pose.orientation.x")?,
                r.f64("pose.orientation.y")?,
                r.f64("pose.orientation.z")?,
                r.f64("pose.orientation.w")?,
            ];
            Place::Local { x, y, z, yaw: yaw(q[0], q[1], q[2], q[3]) }
        }
    };
    Ok(Reading { stamp_ns, frame_id, at })
}

fn foxglove_proto(message: PoseType, data: &[u8]) -> Result<Reading, String> {
    use super::foxglove::{LocationFix, PoseInFrame};
    let stamp = |t: Option<super::foxglove::Timestamp>| {
        t.map(|t| stamp_ns(t.seconds, i64::from(t.nanos))).transpose().map(Option::flatten)
    };
    match message {
        PoseType::LocationFix => {
            let m =
                LocationFix::decode(data).map_err(|e| format!("cannot decode foxglove.LocationFix protobuf: {e}"))?;
            Ok(Reading {
                stamp_ns: stamp(m.timestamp)?,
                frame_id: m.frame_id,
                at: Place::Geodetic { latitude: m.latitude, longitude: m.longitude, altitude: m.altitude },
            })
        }
        _ => {
            let m =
                PoseInFrame::decode(data).map_err(|e| format!("cannot decode foxglove.PoseInFrame protobuf: {e}"))?;
            let pose = m.pose.unwrap_or_default();
            let (p, q) = (pose.position.unwrap_or_default(), pose.orientation);
            Ok(Reading {
                stamp_ns: stamp(m.timestamp)?,
                frame_id: m.frame_id,
                at: Place::Local { x: p.x, y: p.y, z: p.z, yaw: q.and_then(|q| yaw(q.x, q.y, q.z, q.w)) },
            })
        }
    }
}

#[derive(Deserialize, Default)]
struct JsonVec {
    #[serde(default)]
    x: f64,
    #[serde(default)]
    y: f64,
    #[serde(default)]
    z: f64,
    #[serde(default)]
    w: Option<f64>,
}

#[derive(Deserialize, Default)]
struct JsonPose {
    #[serde(default)]
    position: JsonVec,
    orientation: Option<JsonVec>,
}

#[derive(Deserialize)]
struct JsonPoseMessage<'a> {
    #[serde(default)]
    timestamp: Option<JsonTime>,
    #[serde(default, borrow)]
    frame_id: Cow<'a, str>,
    latitude: Option<f64>,
    longitude: Option<f64>,
    #[serde(default)]
    altitude: Option<f64>,
    #[serde(default)]
    pose: Option<JsonPose>,
}

fn foxglove_json(message: PoseType, data: &[u8]) -> Result<Reading, String> {
    let m: JsonPoseMessage = serde_json::from_slice(data)
        .map_err(|e| format!("cannot decode {} JSON: {e}", PoseKind { message, wire: Wire::Cdr }.name()))?;
    let stamp_ns = m.timestamp.map(JsonTime::stamp_ns).transpose()?.flatten();
    let at = match message {
        PoseType::LocationFix => match (m.latitude, m.longitude) {
            (Some(latitude), Some(longitude)) => {
                Place::Geodetic { latitude, longitude, altitude: m.altitude.unwrap_or(0.0) }
            }
            _ => return Err("foxglove.LocationFix JSON lacks latitude or longitude".into()),
        },
        _ => {
            let pose = m.pose.ok_or("foxglove.PoseInFrame JSON lacks its pose")?;
            let p = pose.position;
            let yaw = pose.orientation.and_then(|q| yaw(q.x, q.y, q.z, q.w.unwrap_or(1.0)));
            Place::Local { x: p.x, y: p.y, z: p.z, yaw }
        }
    };
    Ok(Reading { stamp_ns, frame_id: m.frame_id.into_owned(), at })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A ROS 2 NavSatFix as CDR (little-endian), laid out by hand from the message
    /// definition: header, status {int8, uint16}, three float64 at 8-byte alignment,
    /// the covariance and its type.
    fn navsatfix_cdr(status: i8, lat: f64, lon: f64) -> Vec<u8> {
        let mut b = vec![0, 1, 0, 0];
        let body_start = b.len();
        b.extend(5i32.to_le_bytes());
        b.extend(7u32.to_le_bytes());
        b.extend(4u32.to_le_bytes());
        b.extend(b"gps\0");
        b.push(status as u8);
        b.push(0); // align the uint16
        b.extend(1u16.to_le_bytes());
        while (b.len() - body_start) % 8 != 0 {
            b.push(0);
        }
        for v in [lat, lon, 12.5] {
            b.extend(v.to_le_bytes());
        }
        for _ in 0..9 {
            b.extend(0f64.to_le_bytes());
        }
        b.push(0);
        b
    }

    #[test]
    fn a_ros2_navsatfix_decodes_and_no_fix_is_said() {
        let kind = classify_pose("sensor_msgs/msg/NavSatFix", "ros2msg", "cdr").unwrap();
        let r = decode_pose(kind, &navsatfix_cdr(0, 59.5, 10.25)).unwrap();
        assert_eq!(r.stamp_ns, Some(5_000_000_007));
        assert_eq!(r.frame_id, "gps");
        assert_eq!(r.at, Place::Geodetic { latitude: 59.5, longitude: 10.25, altitude: 12.5 });
        assert_eq!(decode_pose(kind, &navsatfix_cdr(-1, 59.5, 10.25)).unwrap().at, Place::NoFix);
        let cut = navsatfix_cdr(0, 1.0, 2.0);
        assert!(decode_pose(kind, &cut[..30]).unwrap_err().contains("truncated"));
    }

    #[test]
    fn quaternions_give_the_heading_and_unset_ones_none() {
        let half = std::f64::consts::FRAC_PI_4;
        let y = yaw(0.0, 0.0, half.sin(), half.cos()).unwrap();
        assert!((y - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert_eq!(yaw(0.0, 0.0, 0.0, 0.0), None);
    }

    #[test]
    fn foxglove_json_and_protobuf_read_alike() {
        let kind = classify_pose("foxglove.PoseInFrame", "jsonschema", "json").unwrap();
        let r = decode_pose(
            kind,
            br#"{"timestamp":{"sec":3,"nsec":4},"frame_id":"map","pose":{"position":{"x":1,"y":2,"z":3},"orientation":{"x":0,"y":0,"z":0,"w":1}}}"#,
        )
        .unwrap();
        assert_eq!(r.at, Place::Local { x: 1.0, y: 2.0, z: 3.0, yaw: Some(0.0) });
        let proto = super::super::foxglove::LocationFix {
            timestamp: Some(super::super::foxglove::Timestamp { seconds: 3, nanos: 4 }),
            latitude: 1.5,
            longitude: 2.5,
            ..Default::default()
        };
        let kind = classify_pose("foxglove.LocationFix", "protobuf", "protobuf").unwrap();
        let r = decode_pose(kind, &proto.encode_to_vec()).unwrap();
        assert_eq!(r.stamp_ns, Some(3_000_000_004));
        assert_eq!(r.at, Place::Geodetic { latitude: 1.5, longitude: 2.5, altitude: 0.0 });
        assert_eq!(classify_pose("foxglove.RawImage", "protobuf", "protobuf"), None);
    }
}
