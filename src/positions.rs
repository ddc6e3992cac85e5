//! Where the robot was: each frame's position from the logs' own GNSS fixes, poses and
//! odometry (or a CSV beside an image folder), in metres in one local frame shared by
//! both traverses.
//!
//! A traverse's position messages are read once, before the stream, into a [`Track`]
//! (a few bytes per fix: an hours-long log's GNSS is megabytes, not the images'
//! gigabytes). Geodetic fixes become east-north-up metres about the reference's first
//! fix (through `map_3d`). A frame's position is interpolated to its stamp between the
//! fixes around it, never extrapolated; a frame with no fix within `max_gap_s` on
//! either side has none, and is counted rather than guessed.
//!
//! [`RunPositions`] holds the reference frames' positions and the query track for a
//! matching run: ground truth by distance ([`RunPositions::within`]) and the error of
//! every answer in metres follow from them.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::source::messages::poses::{classify_pose, decode_pose, Place, POSE_SCHEMAS};
use crate::source::{McapLog, StampSource};

/// Where a traverse's positions come from.
#[derive(Debug, Clone, PartialEq)]
pub enum PoseInput {
    /// A topic of the traverse's MCAP log.
    Topic(String),
    /// A CSV file: `stamp_ns,latitude,longitude[,altitude]`, `stamp_ns,x,y[,z][,yaw]`,
    /// or `frame,...` for one row per frame.
    Csv(PathBuf),
}

impl PoseInput {
    /// `--poses VALUE`: an existing file or a name ending `.csv` is a CSV, anything else
    /// a topic.
    pub fn parse(value: &str) -> PoseInput {
        let p = Path::new(value);
        if p.is_file() || value.to_ascii_lowercase().ends_with(".csv") {
            PoseInput::Csv(p.to_path_buf())
        } else {
            PoseInput::Topic(value.to_string())
        }
    }
}

/// `[poses]`, resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct PosesSettings {
    pub reference: PoseInput,
    pub query: PoseInput,
    /// A frame farther than this from the fixes on either side has no position.
    pub max_gap_s: f64,
    /// Accept local poses whose frames differ between the traverses.
    pub any_frame: bool,
}

/// The default of `max_gap_s`.
pub const MAX_GAP_S: f64 = 2.0;

/// Below this much travel the direction of travel is noise: no heading from it.
const MIN_TRAVEL_M: f64 = 1.0;
/// The direction of travel is taken over this long either side of a fix.
const TRAVEL_WINDOW_NS: i64 = 1_000_000_000;

/// A position in local metres (x east, y north for geodetic input) and the heading,
/// radians from +x towards +y, when known.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub x: f64,
    pub y: f64,
    pub yaw: Option<f64>,
}

impl Pose {
    /// Horizontal distance in metres.
    pub fn distance(&self, o: &Pose) -> f64 {
        (self.x - o.x).hypot(self.y - o.y)
    }

    /// The angle between two headings in degrees (None when either is unknown).
    pub fn yaw_difference_deg(&self, o: &Pose) -> Option<f64> {
        let (a, b) = (self.yaw?, o.yaw?);
        Some(angle_diff(a, b).abs().to_degrees())
    }
}

/// `b - a`, wrapped into -pi..pi.
fn angle_diff(a: f64, b: f64) -> f64 {
    let d = (b - a).rem_euclid(std::f64::consts::TAU);
    if d > std::f64::consts::PI {
        d - std::f64::consts::TAU
    } else {
        d
    }
}

/// The geodetic origin of the local frame: the reference's first fix (degrees, metres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Origin {
    pub latitude: f64,
    pub longitude: f64,
    pub altitude: f64,
}

impl Origin {
    /// East and north metres of a geodetic position (WGS 84).
    pub fn to_local(&self, latitude: f64, longitude: f64, altitude: f64) -> (f64, f64) {
        let (e, n, _) = map_3d::geodetic2enu(
            latitude.to_radians(),
            longitude.to_radians(),
            altitude,
            self.latitude.to_radians(),
            self.longitude.to_radians(),
            self.altitude,
            map_3d::Ellipsoid::WGS84,
        );
        (e, n)
    }

    /// Latitude and longitude (degrees) of local metres, at the origin's altitude.
    pub fn to_geodetic(&self, x: f64, y: f64) -> (f64, f64) {
        let (lat, lon, _) = map_3d::enu2geodetic(
            x,
            y,
            0.0,
            self.latitude.to_radians(),
            self.longitude.to_radians(),
            self.altitude,
            map_3d::Ellipsoid::WGS84,
        );
        (lat.to_degrees(), lon.to_degrees())
    }
}

/// One fix as read: a stamp (or frame number) and where.
#[derive(Debug, Clone, Copy)]
struct Sample {
    key: i64,
    /// Latitude, longitude, altitude (geodetic) or x, y, z (local), until localised;
    /// then x, y, z in the local frame.
    p: [f64; 3],
    yaw: Option<f64>,
}

/// How a track's samples are keyed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Keyed {
    /// By time (ns): frames are interpolated to their stamps.
    Stamps,
    /// By frame number in the traverse (a CSV's `frame` column): one row per frame.
    Frames,
}

/// One traverse's positions.
#[derive(Debug, Clone)]
pub struct Track {
    /// What it was read from, for messages: "LOG topic /gnss" or a CSV path.
    pub source: String,
    pub path: PathBuf,
    /// The local frame of its poses ("" for geodetic fixes and CSVs).
    pub frame_id: String,
    pub geodetic: bool,
    pub keyed: Keyed,
    samples: Vec<Sample>,
    /// What was skipped or reordered while reading, one line each (warnings).
    pub notes: Vec<String>,
    max_gap_ns: i64,
    localised: bool,
}

impl Track {
    /// Reads a traverse's positions: `traverse` is its log or image folder.
    pub fn read(input: &PoseInput, traverse: &Path, stamp: StampSource, max_gap_s: f64) -> Result<Track> {
        let max_gap_ns = (max_gap_s * 1e9).round() as i64;
        match input {
            PoseInput::Topic(topic) => {
                if traverse.is_dir() {
                    return Err(Error::Usage(format!(
                        "{}: [poses] names topic {topic:?}, but this traverse is an image folder: give its positions \
                         as a CSV (file / reference_file / query_file)",
                        traverse.display()
                    )));
                }
                read_topic(traverse, topic, stamp, max_gap_ns)
            }
            PoseInput::Csv(path) => read_csv(path, max_gap_ns),
        }
    }

    /// How many fixes it holds.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// The first fix's position as read (the origin, for geodetic tracks).
    fn first(&self) -> Option<[f64; 3]> {
        self.samples.first().map(|s| s.p)
    }

    /// Time span covered, ns (stamped tracks).
    pub fn span_ns(&self) -> Option<(i64, i64)> {
        (self.keyed == Keyed::Stamps && !self.samples.is_empty())
            .then(|| (self.samples[0].key, self.samples[self.samples.len() - 1].key))
    }

    /// Nanoseconds of time within `max_gap_s` of fixes on both sides (stamped tracks):
    /// what frames could be given a position in.
    pub fn covered_ns(&self) -> i64 {
        if self.keyed != Keyed::Stamps {
            return 0;
        }
        self.samples.windows(2).map(|w| w[1].key - w[0].key).filter(|&d| d <= self.max_gap_ns).sum()
    }

    /// Converts to local metres (geodetic tracks about `origin`), then fills the
    /// headings the fixes lack with the direction of travel where the robot moves.
    fn localise(&mut self, origin: Option<&Origin>) {
        if self.localised {
            return;
        }
        if let (true, Some(o)) = (self.geodetic, origin) {
            for s in &mut self.samples {
                let (x, y) = o.to_local(s.p[0], s.p[1], s.p[2]);
                s.p = [x, y, 0.0];
            }
        }
        let window = match self.keyed {
            Keyed::Stamps => TRAVEL_WINDOW_NS,
            Keyed::Frames => 1,
        };
        let n = self.samples.len();
        let mut yaws = Vec::with_capacity(n);
        for i in 0..n {
            let s = self.samples[i];
            if s.yaw.is_some() {
                yaws.push(s.yaw);
                continue;
            }
            // The samples about `window` before and after (the ends: the sample itself).
            let before = self.samples[..i].iter().rposition(|o| s.key - o.key >= window).unwrap_or(0);
            let after = self.samples[i..].iter().position(|o| o.key - s.key >= window).map_or(n - 1, |j| i + j);
            let (a, b) = (self.samples[before].p, self.samples[after].p);
            let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
            yaws.push((dx.hypot(dy) >= MIN_TRAVEL_M).then(|| dy.atan2(dx)));
        }
        for (s, y) in self.samples.iter_mut().zip(yaws) {
            s.yaw = y;
        }
        self.localised = true;
    }

    /// The position at a frame: by its stamp (interpolated) or its number.
    pub fn at(&self, frame: usize, stamp_ns: i64) -> Option<Pose> {
        let pose = |s: &Sample| Pose { x: s.p[0], y: s.p[1], yaw: s.yaw };
        match self.keyed {
            Keyed::Frames => {
                let i = self.samples.binary_search_by_key(&(frame as i64), |s| s.key).ok()?;
                Some(pose(&self.samples[i]))
            }
            Keyed::Stamps => {
                let after = self.samples.partition_point(|s| s.key < stamp_ns);
                if let Some(s) = self.samples.get(after).filter(|s| s.key == stamp_ns) {
                    return Some(pose(s));
                }
                // Never extrapolated: a frame before the first fix or after the last has none.
                let (a, b) = (self.samples.get(after.checked_sub(1)?)?, self.samples.get(after)?);
                if stamp_ns - a.key > self.max_gap_ns || b.key - stamp_ns > self.max_gap_ns {
                    return None;
                }
                let f = (stamp_ns - a.key) as f64 / (b.key - a.key) as f64;
                let yaw = match (a.yaw, b.yaw) {
                    (Some(ya), Some(yb)) => Some(ya + f * angle_diff(ya, yb)),
                    (y, None) | (None, y) => y,
                };
                Some(Pose { x: a.p[0] + f * (b.p[0] - a.p[0]), y: a.p[1] + f * (b.p[1] - a.p[1]), yaw })
            }
        }
    }
}

fn bad(path: &Path, reason: impl Into<String>) -> Error {
    Error::Positions { path: path.to_path_buf(), reason: reason.into() }
}

/// Skipped fixes by why, for one warning.
#[derive(Default)]
struct Skipped {
    no_fix: usize,
    not_finite: usize,
    out_of_range: usize,
}

impl Skipped {
    fn check(&mut self, geodetic: bool, p: [f64; 3]) -> bool {
        if !(p[0].is_finite() && p[1].is_finite()) {
            self.not_finite += 1;
            return false;
        }
        if geodetic && (p[0].abs() > 90.0 || p[1].abs() > 180.0) {
            self.out_of_range += 1;
            return false;
        }
        true
    }

    fn note(&self, total: usize) -> Option<String> {
        let mut parts = Vec::new();
        if self.no_fix > 0 {
            parts.push(format!("{} without a fix (NO_FIX)", self.no_fix));
        }
        if self.not_finite > 0 {
            parts.push(format!("{} with a NaN or infinite coordinate", self.not_finite));
        }
        if self.out_of_range > 0 {
            parts.push(format!("{} with latitude or longitude out of range", self.out_of_range));
        }
        (!parts.is_empty()).then(|| format!("{} of {total} positions skipped: {}", self.skipped(), parts.join(", ")))
    }

    fn skipped(&self) -> usize {
        self.no_fix + self.not_finite + self.out_of_range
    }
}

/// Orders samples by key, saying so when they came out of order, and keeps one per key
/// (the last).
fn order(samples: &mut Vec<Sample>, source: &str, notes: &mut Vec<String>) {
    let backwards = samples.windows(2).filter(|w| w[1].key < w[0].key).count();
    if backwards > 0 {
        notes.push(format!("{source}: {backwards} position(s) go backwards in time; they are put in time order"));
        samples.sort_by_key(|s| s.key);
    }
    let before = samples.len();
    samples.dedup_by(|later, earlier| {
        if later.key == earlier.key {
            *earlier = *later;
            true
        } else {
            false
        }
    });
    if samples.len() < before {
        notes
            .push(format!("{source}: {} position(s) repeat a stamp; the last of each is used", before - samples.len()));
    }
}

fn read_topic(log_path: &Path, topic: &str, stamp: StampSource, max_gap_ns: i64) -> Result<Track> {
    let log = McapLog::open_all(log_path)?;
    let found: Vec<_> = log.channels.iter().filter(|c| c.topic == topic).collect();
    if found.is_empty() {
        let all: Vec<String> = log.channels.iter().map(|c| format!("{} ({})", c.topic, c.schema)).collect();
        return Err(bad(
            log_path,
            format!(
                "no position topic {topic:?}; the log's topics are: {}",
                if all.is_empty() { "(none)".into() } else { all.join(", ") }
            ),
        ));
    }
    let mut kinds = std::collections::BTreeMap::new();
    for c in &found {
        match classify_pose(&c.schema, &c.schema_encoding, &c.message_encoding) {
            Some(k) => {
                kinds.insert(c.id, k);
            }
            None => {
                return Err(bad(
                    log_path,
                    format!(
                    "topic {topic:?} has schema {:?} ({} / {}), which camal does not read as positions; it reads {} \
                         (ROS 2, ROS 1, and the Foxglove ones in protobuf or JSON)",
                    c.schema,
                    c.schema_encoding,
                    c.message_encoding,
                    POSE_SCHEMAS.join(", ")
                ),
                ))
            }
        }
    }
    let geodetic = kinds.values().next().is_some_and(|k| k.geodetic());
    if kinds.values().any(|k| k.geodetic() != geodetic) {
        return Err(bad(log_path, format!("topic {topic:?} mixes geodetic fixes and local poses")));
    }
    let source = format!("{} topic {topic}", log_path.display());
    let mut samples = Vec::new();
    let mut skipped = Skipped::default();
    let mut frames: Vec<String> = Vec::new();
    let mut total = 0usize;
    let mut failure = None;
    let ids: std::collections::BTreeSet<u16> = kinds.keys().copied().collect();
    log.for_each_on(&ids, &mut |m| {
        let Some(&kind) = kinds.get(&m.channel.id) else { return true };
        total += 1;
        let r = match decode_pose(kind, &m.data) {
            Ok(r) => r,
            Err(reason) => {
                failure = Some(Error::Message {
                    path: log_path.to_path_buf(),
                    topic: topic.to_string(),
                    log_time: m.log_time,
                    reason,
                });
                return false;
            }
        };
        let key = match (stamp, r.stamp_ns) {
            (StampSource::Header, Some(s)) => s,
            _ => m.log_time as i64,
        };
        let (p, yaw) = match r.at {
            Place::NoFix => {
                skipped.no_fix += 1;
                return true;
            }
            Place::Geodetic { latitude, longitude, altitude } => {
                ([latitude, longitude, if altitude.is_finite() { altitude } else { 0.0 }], None)
            }
            Place::Local { x, y, z, yaw } => ([x, y, z], yaw),
        };
        if !skipped.check(geodetic, p) {
            return true;
        }
        if !geodetic && !frames.contains(&r.frame_id) {
            frames.push(r.frame_id);
        }
        samples.push(Sample { key, p, yaw });
        true
    })?;
    if let Some(e) = failure {
        return Err(e);
    }
    let mut notes = Vec::new();
    if let Some(n) = skipped.note(total) {
        notes.push(format!("{source}: {n}"));
    }
    if samples.is_empty() {
        return Err(bad(
            log_path,
            match total {
                0 => format!("topic {topic:?} has no messages"),
                _ => format!("topic {topic:?} has no usable position: {}", skipped.note(total).unwrap_or_default()),
            },
        ));
    }
    if frames.len() > 1 {
        return Err(bad(
            log_path,
            format!("topic {topic:?} gives poses in several frames ({}): camal needs one", frames.join(", ")),
        ));
    }
    order(&mut samples, &source, &mut notes);
    Ok(Track {
        source,
        path: log_path.to_path_buf(),
        frame_id: frames.pop().unwrap_or_default(),
        geodetic,
        keyed: Keyed::Stamps,
        samples,
        notes,
        max_gap_ns,
        localised: false,
    })
}

fn read_csv(path: &Path, max_gap_ns: i64) -> Result<Track> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let text = text.strip_prefix('\u{feff}').unwrap_or(&text);
    let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
    let Some((_, header)) = lines.next() else {
        return Err(bad(path, "the file is empty: it needs a header such as `stamp_ns,latitude,longitude`"));
    };
    let cols: Vec<&str> = header.split(',').map(str::trim).collect();
    let col = |name: &str| cols.iter().position(|c| *c == name);
    let (key_col, keyed) = match (col("stamp_ns"), col("frame")) {
        (Some(c), None) => (c, Keyed::Stamps),
        (None, Some(c)) => (c, Keyed::Frames),
        (Some(_), Some(_)) => return Err(bad(path, "the header has both `stamp_ns` and `frame`; keep one")),
        (None, None) => return Err(bad(path, format!("the header {header:?} has no `stamp_ns` or `frame` column"))),
    };
    let (geodetic, a, b, c, yaw_col) = match (col("latitude"), col("longitude"), col("x"), col("y")) {
        (Some(la), Some(lo), None, None) => (true, la, lo, col("altitude"), None),
        (None, None, Some(x), Some(y)) => (false, x, y, col("z"), col("yaw")),
        (Some(_), None, ..) | (None, Some(_), ..) => {
            return Err(bad(path, format!("the header {header:?} has one of `latitude` and `longitude` but not both")))
        }
        (None, None, ..) => {
            return Err(bad(
                path,
                format!("the header {header:?} needs `latitude,longitude` (degrees) or `x,y` (metres)"),
            ))
        }
        _ => return Err(bad(path, format!("the header {header:?} has both geodetic and local columns; keep one"))),
    };
    let mut samples = Vec::new();
    let mut skipped = Skipped::default();
    let mut total = 0;
    for (i, line) in lines {
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        if fields.len() != cols.len() {
            return Err(bad(
                path,
                format!("line {}: {} fields where the header has {}", i + 1, fields.len(), cols.len()),
            ));
        }
        let num = |c: usize| -> Result<f64> {
            let s = fields[c];
            if s.is_empty() {
                return Ok(f64::NAN);
            }
            s.parse::<f64>().map_err(|_| bad(path, format!("line {}: `{}` is {s:?}, not a number", i + 1, cols[c])))
        };
        let key = fields[key_col].parse::<i64>().map_err(|_| {
            bad(path, format!("line {}: `{}` is {:?}, not an integer", i + 1, cols[key_col], fields[key_col]))
        })?;
        total += 1;
        let p = [num(a)?, num(b)?, c.map(num).transpose()?.filter(|v| v.is_finite()).unwrap_or(0.0)];
        if !skipped.check(geodetic, p) {
            continue;
        }
        let yaw = yaw_col.map(num).transpose()?.filter(|v| v.is_finite());
        samples.push(Sample { key, p, yaw });
    }
    let source = path.display().to_string();
    let mut notes = Vec::new();
    if let Some(n) = skipped.note(total) {
        notes.push(format!("{source}: {n}"));
    }
    if samples.is_empty() {
        return Err(bad(path, "it has no usable position row"));
    }
    order(&mut samples, &source, &mut notes);
    Ok(Track {
        source,
        path: path.to_path_buf(),
        frame_id: String::new(),
        geodetic,
        keyed,
        samples,
        notes,
        max_gap_ns,
        localised: false,
    })
}

/// Reference positions bucketed by a square grid, for the references within a radius.
struct Grid {
    cell: f64,
    cells: HashMap<(i64, i64), Vec<u32>>,
}

impl Grid {
    fn new(cell: f64, poses: &[Option<Pose>]) -> Grid {
        let mut cells: HashMap<(i64, i64), Vec<u32>> = HashMap::new();
        for (i, p) in poses.iter().enumerate() {
            if let Some(p) = p {
                cells.entry(Self::key(cell, p)).or_default().push(i as u32);
            }
        }
        Grid { cell, cells }
    }

    fn key(cell: f64, p: &Pose) -> (i64, i64) {
        ((p.x / cell).floor() as i64, (p.y / cell).floor() as i64)
    }

    /// Candidates within `r` of `p` (a superset: the caller checks the distance).
    fn near(&self, p: &Pose, r: f64, out: &mut Vec<u32>) {
        let span = (r / self.cell).ceil() as i64;
        let (cx, cy) = Self::key(self.cell, p);
        for dx in -span..=span {
            for dy in -span..=span {
                if let Some(v) = self.cells.get(&(cx + dx, cy + dy)) {
                    out.extend_from_slice(v);
                }
            }
        }
    }
}

/// How many frames of a traverse have a position.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Coverage {
    pub source: String,
    pub frames: usize,
    pub with_position: usize,
}

/// Reads both traverses' positions and checks that they can be compared: both
/// geodetic or both local, and local poses in one frame (unless `frame = "any"`). What
/// [`crate::job::Job::preflight`] runs before the long work, and the run again.
pub fn read_pair(
    settings: &PosesSettings,
    reference: &Path,
    query: &Path,
    stamp: StampSource,
) -> Result<(Track, Track)> {
    let r = Track::read(&settings.reference, reference, stamp, settings.max_gap_s)?;
    let q = Track::read(&settings.query, query, stamp, settings.max_gap_s)?;
    if r.geodetic != q.geodetic {
        let what = |t: &Track| if t.geodetic { "geodetic fixes" } else { "local poses" };
        return Err(bad(
            &q.path,
            format!(
                "the query's positions ({}, {}) and the reference's ({}, {}) cannot be compared: both must be \
                 geodetic or both local",
                what(&q),
                q.source,
                what(&r),
                r.source
            ),
        ));
    }
    if !r.geodetic
        && !settings.any_frame
        && !r.frame_id.is_empty()
        && !q.frame_id.is_empty()
        && r.frame_id != q.frame_id
    {
        return Err(bad(
            &q.path,
            format!(
                "the query's poses are in frame {:?} ({}), the reference's in {:?} ({}): positions in two frames \
                 cannot be compared (say `frame = \"any\"` in [poses] if they are the same frame under two names)",
                q.frame_id, q.source, r.frame_id, r.source
            ),
        ));
    }
    Ok((r, q))
}

/// The positions of a matching run: every reference frame's, and the query's track.
pub struct RunPositions {
    /// The geodetic origin of the local frame, when the positions are geodetic.
    pub origin: Option<Origin>,
    /// By reference traverse position (None: no fix near its stamp).
    pub references: Vec<Option<Pose>>,
    pub reference_coverage: Coverage,
    query: Track,
    /// The query traverse's stride: a `frame` CSV counts files, the traverse keeps every
    /// `every`-th.
    query_every: usize,
    /// The local frame of the poses ("" for geodetic).
    pub frame_id: String,
    grid: Grid,
    scratch: Vec<u32>,
}

impl RunPositions {
    /// Reads both traverses' positions. `reference_stamps` are the reference frames'
    /// stamps by position in their traverse (-1: a frame not in the map), `every` the
    /// traverses' stride and `cell` the grid size (the ground truth's radius).
    pub fn open(
        settings: &PosesSettings,
        reference: &Path,
        query: &Path,
        stamp: StampSource,
        reference_stamps: &[i64],
        every: usize,
        cell: f64,
    ) -> Result<RunPositions> {
        let (mut r, mut q) = read_pair(settings, reference, query, stamp)?;
        let origin = r.geodetic.then(|| {
            let [latitude, longitude, altitude] = r.first().expect("a track has a fix");
            Origin { latitude, longitude, altitude }
        });
        r.localise(origin.as_ref());
        q.localise(origin.as_ref());
        for n in r.notes.iter().chain(&q.notes) {
            eprintln!("warning: {n}");
        }
        let every = every.max(1);
        let references: Vec<Option<Pose>> = reference_stamps
            .iter()
            .enumerate()
            .map(|(i, &s)| if s < 0 && r.keyed == Keyed::Stamps { None } else { r.at(i * every, s) })
            .collect();
        let in_map = reference_stamps.iter().filter(|&&s| s >= 0 || r.keyed == Keyed::Frames).count();
        let reference_coverage = Coverage {
            source: r.source.clone(),
            frames: in_map,
            with_position: references.iter().filter(|p| p.is_some()).count(),
        };
        if reference_coverage.with_position == 0 {
            return Err(bad(
                &r.path,
                format!(
                    "no reference frame has a position: {} covers none of the {} frames' stamps{}",
                    r.source,
                    in_map,
                    span_note(&r, reference_stamps)
                ),
            ));
        }
        if reference_coverage.with_position < in_map {
            eprintln!(
                "warning: {}: {} of the {} reference frames have no position (no fix within {} s either side); they \
                 are never a true match",
                r.source,
                in_map - reference_coverage.with_position,
                in_map,
                settings.max_gap_s
            );
        }
        let grid = Grid::new(cell.max(0.5), &references);
        Ok(RunPositions {
            origin,
            references,
            reference_coverage,
            frame_id: r.frame_id.clone(),
            query: q,
            query_every: every,
            grid,
            scratch: Vec::new(),
        })
    }

    /// Where the query track comes from.
    pub fn query_source(&self) -> &str {
        &self.query.source
    }

    /// The query frame's position.
    pub fn query_at(&self, index: usize, stamp_ns: i64) -> Option<Pose> {
        self.query.at(index * self.query_every, stamp_ns)
    }

    /// The reference frame's position (by position in its traverse).
    pub fn reference(&self, i: usize) -> Option<Pose> {
        self.references.get(i).copied().flatten()
    }

    /// Metres between consecutive reference frames (the median over the route), or
    /// None when the references with a position are too few or never apart.
    pub fn spacing_m(&self) -> Option<f64> {
        let mut d: Vec<f64> = self.references.windows(2).filter_map(|w| Some(w[0]?.distance(&w[1]?))).collect();
        if d.is_empty() {
            return None;
        }
        d.sort_by(f64::total_cmp);
        Some(d[d.len() / 2]).filter(|&m| m > 0.01)
    }

    /// A position as the review's map draws it.
    pub fn map_point(&self, p: &Pose) -> crate::sink::MapPoint {
        crate::sink::MapPoint { x: p.x, y: p.y, geo: self.origin.map(|o| o.to_geodetic(p.x, p.y)) }
    }

    /// The reference route for the map: the positions of the reference frames, in
    /// traverse order.
    pub fn route(&self) -> Vec<crate::sink::MapPoint> {
        self.references.iter().flatten().map(|p| self.map_point(p)).collect()
    }

    /// The reference frames within `radius_m` of `p` (and within `max_yaw_deg` of its
    /// heading, where both headings are known), in traverse order.
    pub fn within(&mut self, p: &Pose, radius_m: f64, max_yaw_deg: Option<f64>) -> Vec<usize> {
        self.scratch.clear();
        self.grid.near(p, radius_m, &mut self.scratch);
        let mut out: Vec<usize> = self
            .scratch
            .iter()
            .map(|&i| i as usize)
            .filter(|&i| {
                let r = self.references[i].expect("gridded references have positions");
                r.distance(p) <= radius_m && max_yaw_deg.is_none_or(|m| r.yaw_difference_deg(p).is_none_or(|d| d <= m))
            })
            .collect();
        out.sort_unstable();
        out
    }
}

fn span_note(track: &Track, stamps: &[i64]) -> String {
    let Some((a, b)) = track.span_ns() else { return String::new() };
    let known: Vec<i64> = stamps.iter().copied().filter(|&s| s >= 0).collect();
    match (known.iter().min(), known.iter().max()) {
        (Some(lo), Some(hi)) => format!(
            " (its fixes span {:.3} s from {a} ns; the frames span {:.3} s from {lo} ns)",
            (b - a) as f64 / 1e9,
            (hi - lo) as f64 / 1e9
        ),
        _ => String::new(),
    }
}

/// The query's odometry as the sequence stage takes it: how many reference places the
/// robot advanced since the previous frame. Only increments are used (odometry drifts),
/// over the reference route's spacing.
pub struct Odometry {
    track: Track,
    every: usize,
    spacing_m: f64,
    /// The previous frame's odometry position.
    last: Option<Pose>,
    /// More places than this between two frames is a jump of the odometry (a reset), not
    /// motion: that frame goes without.
    max_places: f64,
    /// Frames given an advance, and frames seen.
    pub used: usize,
    pub frames: usize,
}

impl Odometry {
    /// Reads the query's odometry; `spacing_m` is the reference's metres per place,
    /// `max_places` the most places a frame can advance.
    pub fn open(
        input: &PoseInput,
        query: &Path,
        stamp: StampSource,
        max_gap_s: f64,
        every: usize,
        spacing_m: f64,
        max_places: f64,
    ) -> Result<Odometry> {
        let mut track = Self::read(input, query, stamp, max_gap_s)?;
        track.localise(None);
        for n in &track.notes {
            eprintln!("warning: {n}");
        }
        Ok(Odometry { track, every: every.max(1), spacing_m, last: None, max_places, used: 0, frames: 0 })
    }

    /// Reads an odometry track, refusing geodetic fixes (what preflight checks too).
    pub fn read(input: &PoseInput, query: &Path, stamp: StampSource, max_gap_s: f64) -> Result<Track> {
        let track = Track::read(input, query, stamp, max_gap_s)?;
        if track.geodetic {
            return Err(bad(
                &track.path,
                format!(
                    "{} holds geodetic fixes: the sequence stage's odometry is the robot's own (wheel or visual \
                     odometry: nav_msgs/Odometry, PoseStamped, a CSV of x,y), not the GNSS that positions come from",
                    track.source
                ),
            ));
        }
        Ok(track)
    }

    /// Places advanced since the frame given before (None: unknown, or a jump).
    pub fn advanced(&mut self, index: usize, stamp_ns: i64) -> Option<f32> {
        self.frames += 1;
        let now = self.track.at(index * self.every, stamp_ns);
        let before = std::mem::replace(&mut self.last, now);
        let places = now?.distance(&before?) / self.spacing_m;
        (places <= self.max_places).then(|| {
            self.used += 1;
            places as f32
        })
    }

    /// Where it was read from.
    pub fn source(&self) -> &str {
        &self.track.source
    }
}

/// Distance statistics of a set of answers' errors.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ErrorStats {
    /// Answers with a known error (query and answer both have a position).
    pub answers: usize,
    pub median: f64,
    pub p90: f64,
    pub p99: f64,
    pub max: f64,
}

impl ErrorStats {
    /// Of errors in metres (any order).
    pub fn of(errors: &[f64]) -> Option<ErrorStats> {
        if errors.is_empty() {
            return None;
        }
        let mut e = errors.to_vec();
        e.sort_by(f64::total_cmp);
        // Linear interpolation between order statistics, as numpy's default percentile.
        let q = |p: f64| {
            let at = p * (e.len() - 1) as f64;
            let (lo, hi) = (at.floor() as usize, at.ceil() as usize);
            e[lo] + (at - lo as f64) * (e[hi] - e[lo])
        };
        Some(ErrorStats { answers: e.len(), median: q(0.5), p90: q(0.9), p99: q(0.99), max: e[e.len() - 1] })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn track(samples: &[(i64, f64, f64)]) -> Track {
        Track {
            source: "test".into(),
            path: "test".into(),
            frame_id: String::new(),
            geodetic: false,
            keyed: Keyed::Stamps,
            samples: samples.iter().map(|&(key, x, y)| Sample { key, p: [x, y, 0.0], yaw: None }).collect(),
            notes: Vec::new(),
            max_gap_ns: 2_000_000_000,
            localised: false,
        }
    }

    #[test]
    fn positions_interpolate_between_fixes_and_never_extrapolate() {
        let mut t = track(&[(0, 0.0, 0.0), (1_000_000_000, 10.0, 0.0), (5_000_000_000, 50.0, 0.0)]);
        t.localise(None);
        let p = t.at(0, 250_000_000).unwrap();
        assert!((p.x - 2.5).abs() < 1e-12 && p.y == 0.0);
        assert!(p.yaw.unwrap().abs() < 1e-12, "moving east: heading 0");
        assert_eq!(t.at(0, -1), None, "before the first fix");
        assert_eq!(t.at(0, 5_000_000_001), None, "after the last fix");
        assert_eq!(t.at(0, 5_000_000_000).map(|p| p.x), Some(50.0), "on the last fix");
        // Turning north: the heading follows the direction of travel.
        let mut turn = track(&[(0, 0.0, 0.0), (1_000_000_000, 0.0, 10.0), (2_000_000_000, 0.0, 20.0)]);
        turn.localise(None);
        let y = turn.at(0, 1_000_000_000).unwrap().yaw.unwrap();
        assert!((y - std::f64::consts::FRAC_PI_2).abs() < 1e-12, "{y}");
        // 1 s to 5 s: 4 s between fixes, more than the 2 s gap on one side.
        assert_eq!(t.at(0, 2_500_000_000), None);
    }

    #[test]
    fn percentiles_are_numpys() {
        let s = ErrorStats::of(&[4.0, 1.0, 3.0, 2.0]).unwrap();
        assert_eq!((s.median, s.max, s.answers), (2.5, 4.0, 4));
        assert!((s.p90 - 3.7).abs() < 1e-12);
        assert!(ErrorStats::of(&[]).is_none());
    }

    #[test]
    fn headings_compare_across_the_wrap() {
        let a = Pose { x: 0.0, y: 0.0, yaw: Some(179f64.to_radians()) };
        let b = Pose { x: 0.0, y: 0.0, yaw: Some((-179f64).to_radians()) };
        assert!((a.yaw_difference_deg(&b).unwrap() - 2.0).abs() < 1e-9);
    }
}
