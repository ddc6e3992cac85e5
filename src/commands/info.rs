//! `camal info`: what a user needs to know about a log before running on it.

use serde::Serialize;

use crate::cli::InfoArgs;
use crate::error::Result;
use crate::positions::{PoseInput, Track, MAX_GAP_S};
use crate::source::messages::poses::classify_pose;
use crate::source::{McapLog, StampSource};

#[derive(Serialize)]
struct Channel<'a> {
    topic: &'a str,
    schema: &'a str,
    schema_encoding: &'a str,
    message_encoding: &'a str,
    messages: u64,
    /// camal can decode it as images.
    image: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    width: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    height: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    decode_error: Option<String>,
    /// camal reads it as positions: what they cover.
    #[serde(skip_serializing_if = "Option::is_none")]
    positions: Option<PositionTopic>,
}

/// A position topic as `[poses]` would read it.
#[derive(Serialize)]
struct PositionTopic {
    kind: &'static str,
    geodetic: bool,
    /// Usable fixes (NO_FIX and NaN ones left out).
    fixes: usize,
    rate_hz: f64,
    /// Seconds from the log's first message to its first and last fix.
    first_s: f64,
    last_s: f64,
    /// Share of the log's span the fixes cover, gaps over 2 s left out.
    coverage: f64,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    notes: Vec<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    error: Option<String>,
}

#[derive(Serialize)]
struct Info<'a> {
    path: String,
    messages: u64,
    start_ns: u64,
    end_ns: u64,
    duration_s: f64,
    has_summary: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    summary_problem: Option<&'a str>,
    channels: Vec<Channel<'a>>,
}

/// What a map file holds (`camal info reference.camaldb`).
#[derive(Serialize)]
struct MapInfo {
    path: String,
    references: usize,
    dims: usize,
    storage: crate::database::Storage,
    bytes_per_reference: usize,
    file_bytes: u64,
    first_row: usize,
    settings: String,
    /// The drives the map was built from (`camal index`, then each `--append`).
    drives: Vec<DriveInfo>,
    #[serde(skip_serializing_if = "Option::is_none")]
    index: Option<IndexInfo>,
}

/// One drive of a map.
#[derive(Serialize)]
struct DriveInfo {
    first_row: usize,
    rows: usize,
    /// The reference input it was encoded from ("" in maps written before maps recorded it).
    source: String,
    /// Its frames' time span (stamps in ns; 0 when the frames have none).
    first_stamp_ns: i64,
    last_stamp_ns: i64,
    span_s: f64,
}

#[derive(Serialize)]
struct IndexInfo {
    path: String,
    lists: usize,
    pq_bytes: usize,
    bytes: usize,
    current: bool,
}

/// Describes a database (and the index beside it), checking every row.
fn map_info(args: &InfoArgs) -> Result<()> {
    let db = crate::database::Database::load(&args.log)?;
    let ip = crate::map::index_path(&args.log);
    let index = if ip.exists() {
        let ix = crate::index::Index::load(&ip)?;
        Some(IndexInfo {
            path: ip.display().to_string(),
            lists: ix.lists(),
            pq_bytes: ix.pq_bytes(),
            bytes: ix.bytes(),
            current: ix.database == db.content_id(),
        })
    } else {
        None
    };
    let drives = db
        .drive_rows()
        .into_iter()
        .map(|(d, rows)| {
            // A shard holds the stamps of its own rows only.
            let local =
                rows.start.max(db.first_row) - db.first_row..rows.end.min(db.first_row + db.len()) - db.first_row;
            let stamps = db.stamps_ns.get(local).unwrap_or_default();
            let (first, last) = (stamps.iter().copied().min().unwrap_or(0), stamps.iter().copied().max().unwrap_or(0));
            DriveInfo {
                first_row: rows.start,
                rows: rows.len(),
                source: d.source,
                first_stamp_ns: first,
                last_stamp_ns: last,
                span_s: (last - first) as f64 / 1e9,
            }
        })
        .collect();
    let info = MapInfo {
        drives,
        path: args.log.display().to_string(),
        references: db.len(),
        dims: db.dim,
        storage: db.storage(),
        bytes_per_reference: db.bytes_per_reference(),
        file_bytes: std::fs::metadata(&args.log).map(|m| m.len()).unwrap_or(0),
        first_row: db.first_row,
        settings: db.settings.clone(),
        index,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&info).unwrap_or_default());
        return Ok(());
    }
    println!("{}", info.path);
    println!(
        "  {} references (rows {}..{} of the map), {} dimensions, {:?}: {} bytes each, {:.1} MB on disk; every row checks",
        info.references,
        info.first_row,
        info.first_row + info.references,
        info.dims,
        info.storage,
        info.bytes_per_reference,
        info.file_bytes as f64 / 1e6
    );
    match &info.index {
        Some(ix) => println!(
            "  index {}: {} lists, {} bytes of code per reference, {:.1} MB{}",
            ix.path,
            ix.lists,
            ix.pq_bytes,
            ix.bytes as f64 / 1e6,
            if ix.current { "" } else { " (STALE: it indexes another database; rebuild with `camal index`)" }
        ),
        None => println!("  no index beside it (matching is exhaustive)"),
    }
    for (k, d) in info.drives.iter().enumerate() {
        let src = if d.source.is_empty() { "source not recorded".to_string() } else { d.source.clone() };
        println!(
            "  drive {k}: rows {}..{} ({} frames, {:.1} s), from {src}",
            d.first_row,
            d.first_row + d.rows,
            d.rows,
            d.span_s
        );
    }
    println!("  settings: {}", info.settings);
    Ok(())
}

/// Runs the command.
pub fn run(args: &InfoArgs) -> Result<()> {
    // A database by its name, or by its contents (a renamed one): not an MCAP log.
    if args.log.extension().is_some_and(|e| e == "camaldb") || crate::database::is_database_file(&args.log) {
        return map_info(args);
    }
    let log = McapLog::open_all(&args.log)?;
    let sizes = log.probe_sizes();
    let span_ns = log.end_time.saturating_sub(log.start_time) as f64;
    let position = |c: &crate::source::mcap::ChannelInfo| -> Option<PositionTopic> {
        let kind = classify_pose(&c.schema, &c.schema_encoding, &c.message_encoding)?;
        let input = PoseInput::Topic(c.topic.clone());
        let mut p = PositionTopic {
            kind: kind.name(),
            geodetic: kind.geodetic(),
            fixes: 0,
            rate_hz: 0.0,
            first_s: 0.0,
            last_s: 0.0,
            coverage: 0.0,
            notes: Vec::new(),
            error: None,
        };
        match Track::read(&input, &args.log, StampSource::LogTime, MAX_GAP_S) {
            Ok(t) => {
                let (a, b) = t.span_ns().unwrap_or_default();
                p.fixes = t.len();
                p.rate_hz = if b > a { (t.len() - 1) as f64 / ((b - a) as f64 / 1e9) } else { 0.0 };
                p.first_s = (a - log.start_time as i64) as f64 / 1e9;
                p.last_s = (b - log.start_time as i64) as f64 / 1e9;
                p.coverage = if span_ns > 0.0 { (t.covered_ns() as f64 / span_ns).min(1.0) } else { 1.0 };
                p.notes = t.notes;
            }
            Err(e) => p.error = Some(e.to_string()),
        }
        Some(p)
    };
    let channels: Vec<Channel> = log
        .channels
        .iter()
        .map(|c| {
            let size = sizes.iter().find(|(t, _)| t == &c.topic).map(|(_, s)| s);
            Channel {
                positions: position(c),
                topic: &c.topic,
                schema: &c.schema,
                schema_encoding: &c.schema_encoding,
                message_encoding: &c.message_encoding,
                messages: c.messages,
                image: c.kind.is_some(),
                width: size.and_then(|s| s.as_ref().ok()).map(|s| s.0),
                height: size.and_then(|s| s.as_ref().ok()).map(|s| s.1),
                decode_error: size.and_then(|s| s.as_ref().err()).cloned(),
            }
        })
        .collect();
    let info = Info {
        path: args.log.display().to_string(),
        messages: log.messages,
        start_ns: log.start_time,
        end_ns: log.end_time,
        duration_s: log.end_time.saturating_sub(log.start_time) as f64 / 1e9,
        has_summary: log.summary_problem.is_none(),
        summary_problem: log.summary_problem.as_deref(),
        channels,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&info).unwrap_or_default());
        return Ok(());
    }
    println!("{}", info.path);
    println!(
        "messages {}   duration {:.3} s   ({} .. {} ns)   summary: {}",
        info.messages,
        info.duration_s,
        info.start_ns,
        info.end_ns,
        info.summary_problem.unwrap_or("yes")
    );
    let tw = info.channels.iter().map(|c| c.topic.len()).max().unwrap_or(5).max(5);
    let sw = info.channels.iter().map(|c| c.schema.len()).max().unwrap_or(6).max(6);
    let ew =
        info.channels.iter().map(|c| c.schema_encoding.len() + c.message_encoding.len() + 1).max().unwrap_or(8).max(8);
    println!("{:<tw$}  {:<sw$}  {:<ew$}  {:>9}  image", "topic", "schema", "encoding", "messages");
    for c in &info.channels {
        let img = match (c.image, c.width, &c.decode_error) {
            (false, _, _) => "-".to_string(),
            (true, Some(w), _) => format!("yes, {w}x{}", c.height.unwrap_or(0)),
            (true, None, Some(e)) => format!("yes, but the first frame fails: {e}"),
            (true, None, None) => "yes".to_string(),
        };
        let enc = format!("{}/{}", c.schema_encoding, c.message_encoding);
        println!("{:<tw$}  {:<sw$}  {:<ew$}  {:>9}  {img}", c.topic, c.schema, enc, c.messages);
    }
    for (c, p) in info.channels.iter().filter_map(|c| Some((c, c.positions.as_ref()?))) {
        match &p.error {
            Some(e) => println!("positions {}: {} that camal cannot use: {e}", c.topic, p.kind),
            None => println!(
                "positions {}: {} ({}), {} fixes at {:.1} Hz from {:.3} s to {:.3} s, covering {:.0}% of the log",
                c.topic,
                p.kind,
                if p.geodetic { "latitude/longitude" } else { "local metres" },
                p.fixes,
                p.rate_hz,
                p.first_s,
                p.last_s,
                100.0 * p.coverage
            ),
        }
        for n in &p.notes {
            println!("  {n}");
        }
    }
    Ok(())
}
