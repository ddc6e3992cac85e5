//! The map's files: a reference database (`reference.camaldb`), the IVF-PQ index beside
//! it (`.camalidx`) when the pipeline has `[index]`, or shards of both
//! (`NAME-03-of-08.camaldb`). Written here ([`write_map`], [`build`]) and opened here
//! ([`open`]) for `camal index`, `camal run`, `camal match` and the Python bindings alike.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use crate::config::IndexSection;
use crate::database::Database;
use crate::error::{Error, Result};
use crate::files::names;
use crate::index::{Index, IndexParams, SearchParams};
use crate::job::Job;
use crate::matcher::Shard;
use crate::projection::Projection;
use crate::vlad::Codebook;

/// Rows widened to f32 at a time while an index is filled.
const ADD_BATCH: usize = 8192;

/// The database file of a map in `dir` when none is named.
pub fn default_database(dir: &Path) -> PathBuf {
    dir.join(names::DATABASE)
}

/// The pipeline's map in its output directory, as `camal run` uses it: the cached
/// database when it was built from the same reference with the same settings (else
/// encoded and saved), and its index when the pipeline has `[index]` (the one beside
/// the database when it indexes exactly these rows, else trained, filled and saved,
/// as `camal index` does).
pub fn build(job: &Job, cb: &Arc<Codebook>, projection: Option<&Arc<Projection>>) -> Result<Map> {
    let path = job.output_file(names::DATABASE)?;
    let mut db = job.database(cb, projection, &path)?;
    db.set_storage(job.pipeline.storage);
    let index = match &job.pipeline.index {
        Some(s) => {
            let ix = match load_index(&path, &db) {
                Ok(ix) => ix,
                Err(_) => {
                    let ip = index_path(&path);
                    job.inputs.check(&ip)?;
                    let ix = filled(&train_index(&db, s)?, &db)?;
                    ix.save(&ip)?;
                    ix
                }
            };
            Some(Arc::new(ix))
        }
        None => None,
    };
    Ok(Map::One { db, index })
}

/// The map at `path` with the rows of `db` (a new drive of the same route) after its
/// own, refused unless both were built by the same pipeline, codebook and projection.
pub fn appended(path: &Path, db: &Database) -> Result<Database> {
    let mut old = Database::load(path)?;
    check_append(path, &old, &db.identity, &db.settings)?;
    old.extend(db);
    // The map is no longer the cache of its first drive alone (`camal run` reuses a
    // database only when its source is the reference it would encode).
    old.source = format!("{}{APPENDED}{}", old.source, db.source);
    Ok(old)
}

/// The map at `path` a drive is to be appended to, opened (its header and small
/// tables; the rows are read by [`appended`]) and checked before anything is encoded:
/// it exists, is a whole map (not one shard of a set) and holds its rows in the
/// pipeline's storage.
pub fn append_target(job: &Job, path: &Path) -> Result<Database> {
    let refuse = |reason: String| Error::Input { path: path.to_path_buf(), reason };
    if !path.exists() {
        return Err(refuse(
            "there is no map to append to: build it first with `camal index` (without --append)".into(),
        ));
    }
    let db = Database::open(path)?;
    if let Some(of) = &db.shard_of {
        return Err(refuse(format!(
            "it is one shard (rows {}..{}) of a map of {} rows: a drive appended to it would overlap the shard \
             after it. Append to the whole map's database and write the shards again (--shards)",
            db.first_row,
            db.first_row + db.len(),
            of.rows
        )));
    }
    let (has, wants) = (db.storage(), job.pipeline.storage);
    if has != wants {
        return Err(refuse(format!(
            "the map stores its rows as {has:?} but the pipeline's [match] storage is {wants:?}: appending would \
             convert every row of the map. Append with the map's storage, or rebuild the map"
        )));
    }
    Ok(db)
}

/// Refuses to append rows of a pipeline with identity `identity` to `old`.
pub fn check_append(path: &Path, old: &Database, identity: &str, settings: &str) -> Result<()> {
    if old.identity != identity {
        return Err(Error::Database {
            path: path.to_path_buf(),
            reason: format!(
                "it was built by a different pipeline, codebook or projection than this one: it cannot take \
                 these frames.\n  database: {}\n  pipeline: {settings}",
                old.settings
            ),
        });
    }
    Ok(())
}

/// Between the sources of a map's drives, in its `source`.
const APPENDED: &str = " + ";

/// Whether a database holds drives appended to its first one.
pub fn is_appended(db: &Database) -> bool {
    db.source.contains(APPENDED)
}

/// The search settings of a pipeline's `[index]`.
pub fn search_params(s: &IndexSection) -> SearchParams {
    SearchParams { nprobe: s.nprobe, candidates: s.candidates }
}

/// An index of exactly the rows of `db`, with the quantisers of `template` (trained
/// once on the whole map: every shard shares them).
fn filled(template: &Index, db: &Database) -> Result<Index> {
    let t = Instant::now();
    let mut ix = template.empty_like();
    fill(&mut ix, db)?;
    ix.database = db.content_id();
    eprintln!(
        "index: {} lists, {} bytes of code per reference, filled in {:.1} s",
        ix.lists(),
        ix.pq_bytes(),
        t.elapsed().as_secs_f64()
    );
    Ok(ix)
}

/// Writes a map: `db` in the pipeline's storage, as one file at `path` or as `shards`
/// files beside it (`NAME-03-of-08.camaldb`), each with its index when the pipeline has
/// `[index]` (quantisers trained once on the whole map). Nothing is written until every
/// part is ready; each file is written atomically. Returns the files written.
pub fn write_map(job: &Job, db: &mut Database, path: &Path, count: usize) -> Result<Vec<PathBuf>> {
    if count == 0 {
        return Err(Error::Usage("--shards must be at least 1".into()));
    }
    if count > db.len() {
        return Err(Error::Usage(format!(
            "--shards {count} is more than the map's {} references: a shard would be empty",
            db.len()
        )));
    }
    db.set_storage(job.pipeline.storage);
    let index = match &job.pipeline.index {
        Some(section) => Some(train_index(db, section)?),
        None => None,
    };
    // Nothing is written until the map and its index are complete: a signal during the
    // index's training (minutes at a million references) stops here, with the old
    // files, if any, untouched.
    if job.pipeline.runtime.interrupt.load(std::sync::atomic::Ordering::Relaxed) {
        return Err(Error::InterruptedBefore { doing: "training the index" });
    }
    let shards = split(db, count);
    let mut indexes = Vec::new();
    if let Some(template) = &index {
        for shard in &shards {
            indexes.push(filled(template, shard)?);
        }
    }
    if job.pipeline.runtime.interrupt.load(std::sync::atomic::Ordering::Relaxed) {
        return Err(Error::InterruptedBefore { doing: "filling the index" });
    }
    // Every file of the map is written before any is renamed into place: a full disk
    // part way leaves the old database and index, a consistent pair, as they were.
    let mut staged = crate::files::Staged::default();
    let mut written = Vec::new();
    for (i, shard) in shards.iter().enumerate() {
        let p = if count == 1 { path.to_path_buf() } else { shard_path(path, i, count) };
        job.inputs.check(&p)?;
        let ip = index_path(&p);
        job.inputs.check(&ip)?;
        // The index renamed first: a database is never left beside an index of its
        // previous contents (which would be refused as stale anyway).
        match indexes.get(i) {
            Some(ix) => ix.save_staged(&ip, &mut staged)?,
            None => staged.remove(&ip),
        }
        shard.save_staged(&p, &mut staged)?;
        written.push(p);
    }
    staged.commit()?;
    Ok(written)
}

/// The index file beside a database file.
pub fn index_path(database: &Path) -> PathBuf {
    database.with_extension(names::INDEX_EXTENSION)
}

/// `NAME-03-of-08.camaldb` for shard 3 of 8 of `NAME.camaldb`.
pub fn shard_path(database: &Path, i: usize, n: usize) -> PathBuf {
    let stem = database.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "reference".into());
    database.with_file_name(format!("{stem}-{i:02}-of-{n:02}.camaldb"))
}

/// Contiguous, near-equal shards, each knowing where its rows start in the map.
pub fn split(db: &Database, n: usize) -> Vec<Database> {
    if n <= 1 {
        return vec![db.clone()];
    }
    // Boundaries at i * len / n: sizes differ by one at most, and none is empty while
    // n <= len (ceil-sized shards leave the last ones empty: 10 rows in 6 shards).
    let len = db.len();
    let of = crate::database::ShardOf { map: db.content_id(), rows: len };
    (0..n)
        .map(|i| {
            let range = i * len / n..(i + 1) * len / n;
            let mut s = db.slice(range.clone());
            s.first_row = db.first_row + range.start;
            s.shard_of = Some(of.clone());
            s
        })
        .collect()
}

/// Trains the index's quantisers on (an even sample of) the whole map: every shard
/// shares them, so per-shard searches merge into exactly the whole map's.
pub fn train_index(db: &Database, section: &IndexSection) -> Result<Index> {
    if db.len() < 256 {
        return Err(Error::Usage(format!(
            "an index needs at least 256 references (one per codeword of its quantiser); this map has {}: \
             match it exhaustively (leave out [index]), which is also faster at this size",
            db.len()
        )));
    }
    let mut params = IndexParams { lists: section.lists, pq_bytes: section.pq_bytes, ..IndexParams::default() };
    // The training sample is held as f32: at most 256 MB of it (65,536 rows at 512
    // dimensions; a few thousand of full 86,016-float descriptors).
    params.train_rows = params.train_rows.min((256 << 20) / (4 * db.dim.max(1))).max(256);
    if db.dim > 8192 {
        eprintln!(
            "warning: indexing {}-dimension descriptors; a projection ([descriptor] dims = 512) makes the map \
             and the index 100x smaller and recognises better",
            db.dim
        );
    }
    let n = db.len();
    let step = n.div_ceil(params.train_rows.max(1)).max(1);
    let mut sample = Vec::with_capacity(n.div_ceil(step) * db.dim);
    let mut row = vec![0f32; db.dim];
    for i in (0..n).step_by(step) {
        crate::database::widen(&db.descriptors, db.dim, i, &mut row);
        sample.extend_from_slice(&row);
    }
    let t = Instant::now();
    let ix = Index::train(&sample, db.dim, &params)?;
    eprintln!("index: quantisers trained on {} references in {:.1} s", n.div_ceil(step), t.elapsed().as_secs_f64());
    Ok(ix)
}

/// Adds every row of `db` to `index` (rows numbered within `db`).
pub fn fill(index: &mut Index, db: &Database) -> Result<()> {
    let mut batch = Vec::with_capacity(ADD_BATCH * db.dim);
    let mut row = vec![0f32; db.dim];
    for start in (0..db.len()).step_by(ADD_BATCH) {
        batch.clear();
        for i in start..(start + ADD_BATCH).min(db.len()) {
            crate::database::widen(&db.descriptors, db.dim, i, &mut row);
            batch.extend_from_slice(&row);
        }
        index.add(&batch, start as u32)?;
    }
    Ok(())
}

/// The index beside `database`, checked to be the index of exactly these rows.
pub fn load_index(database: &Path, db: &Database) -> Result<Index> {
    let p = index_path(database);
    if !p.exists() {
        return Err(Error::Database {
            path: p,
            reason: "the pipeline has [index] but there is no index beside the database: build it with `camal index`"
                .into(),
        });
    }
    let ix = Index::load(&p)?;
    if ix.database != db.content_id() || ix.len() != db.len() || ix.dim() != db.dim {
        return Err(Error::Database {
            path: p,
            reason: format!(
                "index: it indexes another database than {} (stale): rebuild it with `camal index`",
                database.display()
            ),
        });
    }
    Ok(ix)
}

/// A map opened for matching: one database (with its index when the pipeline has
/// `[index]`) or every shard of one.
pub enum Map {
    One {
        db: Database,
        index: Option<Arc<Index>>,
    },
    /// `catalog` names the references of all the shards, in map order.
    Shards {
        catalog: Database,
        shards: Vec<Shard>,
    },
}

/// Opens the map's files (one database, or all its shards in any order), each checked
/// to be built by this pipeline (model, layers, codebook, projection) and the shards to
/// cover the map once, contiguously.
pub fn open(job: &mut Job, paths: &[PathBuf], cb: &Codebook, projection: Option<&Projection>) -> Result<Map> {
    let identity = job.database_identity(cb, projection);
    let mut shards = Vec::new();
    for path in paths {
        // With an index only the candidates' rows are read: map the file and check
        // each block of rows when it is first used, instead of reading it all now.
        let mut db = if job.pipeline.index.is_some() { Database::open(path)? } else { Database::load(path)? };
        job.inputs.add(path);
        if db.is_empty() {
            return Err(Error::Database { path: path.clone(), reason: "it holds no references".into() });
        }
        if db.storage() != job.pipeline.storage {
            // Converting reads every row: check them first.
            db.verify()?;
            db.set_storage(job.pipeline.storage);
        }
        if db.identity != identity {
            return Err(Error::Database {
                path: path.clone(),
                reason: format!(
                    "it was built by a different pipeline (model, layers, N, input size, codebook or projection \
                     differ): rebuild it with `camal index {}`.\n  database: {}\n  pipeline: {}",
                    job.pipeline.source.display(),
                    db.settings,
                    job.database_settings(cb, projection)
                ),
            });
        }
        let index = match job.pipeline.index {
            Some(_) => Some(Arc::new(load_index(path, &db)?)),
            None => None,
        };
        shards.push((path.clone(), Shard { db, index }));
    }
    check_shard_set(&mut shards)?;
    if shards.len() == 1 {
        let (_, Shard { db, index }) = shards.pop().expect("one shard");
        return Ok(Map::One { db, index });
    }
    let mut next = shards.first().map_or(0, |(_, s)| s.db.first_row);
    for (path, s) in &shards {
        if s.db.first_row != next {
            return Err(Error::Database {
                path: path.clone(),
                reason: format!(
                    "this shard starts at row {} of its map but the shards before it end at row {next}: \
                     give every shard of the map, once",
                    s.db.first_row
                ),
            });
        }
        next += s.db.len();
    }
    let catalog = Database::catalog(&shards.iter().map(|(_, s)| &s.db).collect::<Vec<_>>());
    Ok(Map::Shards { catalog, shards: shards.into_iter().map(|(_, s)| s).collect() })
}

/// A set of shards is one map, whole: every shard records the same map, the first
/// starts at its row 0 and together they hold all its rows (the contiguity of what is
/// between is checked by the caller). Shards written before shards recorded their map
/// are taken as given. Sorts the shards into map order.
fn check_shard_set(shards: &mut [(PathBuf, Shard)]) -> Result<()> {
    shards.sort_by_key(|(_, s)| s.db.first_row);
    let Some((first_path, first)) = shards.first() else { return Ok(()) };
    let Some(of) = first.db.shard_of.clone() else { return Ok(()) };
    let refuse = |path: &Path, reason: String| Error::Database { path: path.to_path_buf(), reason };
    for (path, s) in shards.iter() {
        match &s.db.shard_of {
            Some(o) if *o == of => {}
            _ => {
                return Err(refuse(
                    path,
                    format!(
                        "it is a shard of another map than {} (shards of two maps cannot be matched as one)",
                        first_path.display()
                    ),
                ))
            }
        }
    }
    let held: usize = shards.iter().map(|(_, s)| s.db.len()).sum();
    if first.db.first_row != 0 {
        return Err(refuse(
            first_path,
            format!(
                "the map's first shard is missing: this one starts at row {} of {}; give every shard of the map",
                first.db.first_row, of.rows
            ),
        ));
    }
    if held != of.rows {
        let (last_path, _) = shards.last().expect("a shard");
        return Err(refuse(
            last_path,
            format!(
                "the shards given hold {held} of the map's {} rows: the shard(s) after this one are missing; give \
                 every shard of the map",
                of.rows
            ),
        ));
    }
    Ok(())
}

/// Rows of a drive's end that must agree with the rows before its twin for a link.
const LINK_STRETCH: usize = 4;

/// Links between the drives of a map, for the sequence stage: where a drive ends, the row
/// of another drive that shows the same place, so that a query driving on past the end
/// is followed along the other drive. A link needs the end row and its twin to be mutual
/// nearest neighbours (within a row), and the `LINK_STRETCH` rows before them to match in
/// the same order (all but one): a consistent stretch, not one look-alike. Costs a few
/// exhaustive scans per drive when the map is opened; none for a map of one drive, or a
/// shard set's catalogue (which has no rows to scan).
pub fn drive_links(db: &Database) -> Vec<(usize, usize)> {
    drive_links_at(db, &db.drive_starts())
}

/// [`drive_links`] for drives starting at `starts` (the first rows after the first).
pub fn drive_links_at(db: &Database, starts: &[usize]) -> Vec<(usize, usize)> {
    let starts = starts.to_vec();
    if starts.is_empty() || !db.has_rows() {
        return Vec::new();
    }
    let mut bounds = vec![0];
    bounds.extend(starts);
    bounds.push(db.len());
    let drives: Vec<std::ops::Range<usize>> = bounds.windows(2).map(|w| w[0]..w[1]).collect();
    let drive_of = |row: usize| drives.iter().position(|d| d.contains(&row)).unwrap_or(0);
    let mut scores = Vec::new();
    let mut best = |row: usize, within: &dyn Fn(usize) -> bool| -> Option<usize> {
        crate::matcher::score_one(db, &db.descriptor_f32(row), &mut scores);
        (0..db.len()).filter(|&j| within(j)).max_by(|&a, &b| scores[a].total_cmp(&scores[b]).then(b.cmp(&a)))
    };
    let mut links = Vec::new();
    for d in &drives {
        let end = d.end - 1;
        let Some(twin) = best(end, &|j| !d.contains(&j)) else { continue };
        let td = drives[drive_of(twin)].clone();
        if best(twin, &|j| d.contains(&j)).is_none_or(|e| e.abs_diff(end) > 1) {
            continue;
        }
        let mut agree = 0;
        for i in 1..=LINK_STRETCH {
            if end < d.start + i || twin < td.start + i {
                break;
            }
            if best(end - i, &|j| td.contains(&j)).is_some_and(|b| b.abs_diff(twin - i) <= 1) {
                agree += 1;
            }
        }
        if agree + 1 >= LINK_STRETCH {
            links.push((end, twin));
        }
    }
    links
}
