//! `camal index`: encode a reference traverse into a database file, with an IVF-PQ
//! index beside it when the pipeline has `[index]`; or append a drive to a database;
//! or write the map as shards.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use super::Job;
use crate::cli::IndexArgs;
use crate::config::IndexSection;
use crate::database::Database;
use crate::error::{Error, Result};
use crate::index::{Index, IndexParams};

/// Rows widened to f32 at a time while an index is filled.
const ADD_BATCH: usize = 8192;

/// Runs the command.
pub fn run(args: &IndexArgs) -> Result<()> {
    let mut job = Job::open(&args.pipeline, &args.overrides.to_config())?;
    // A drive appended to a map must be encoded as the map was: with the codebook
    // and projection it was built with (cached beside it), not ones retrained on the
    // new drive. The database identity check below makes sure of it.
    job.reuse_trained = args.append;
    job.preflight(false)?;
    if args.shards == 0 {
        return Err(Error::Usage("--shards must be at least 1".into()));
    }
    let out = job.output_dir()?;
    let path = match &args.database {
        Some(p) => p.clone(),
        None => out.join("reference.camaldb"),
    };
    job.inputs.check(&path)?;
    let cb = Arc::new(job.codebook()?);
    let projection = job.projection(&cb)?;
    let (mut db, times) = job.build_database(&cb, projection.as_ref())?;
    let encoded = db.len();
    if args.append {
        let mut old = Database::load(&path)?;
        if old.identity != db.identity {
            return Err(Error::Database {
                path: path.clone(),
                reason: format!(
                    "it was built by a different pipeline, codebook or projection than this one: it cannot take \
                     these frames.\n  database: {}\n  pipeline: {}",
                    old.settings, db.settings
                ),
            });
        }
        old.extend(&db);
        db = old;
    }
    let written = write_map(&job, &mut db, &path, args.shards)?;
    let what = if args.append {
        format!("appended {encoded} references ({} in all)", db.len())
    } else {
        format!("indexed {} references", db.len())
    };
    println!(
        "{what} ({} dimensions, {} bytes each) in {:.1} s into {}",
        db.dim,
        db.bytes_per_reference(),
        times.wall_s,
        written.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
    );
    Ok(())
}

/// Writes a map: `db` in the pipeline's storage, as one file at `path` or as `shards`
/// files beside it (`NAME-03-of-08.camaldb`), each with its index when the pipeline has
/// `[index]` (quantisers trained once on the whole map). Nothing is written until every
/// part is ready; each file is written atomically. Returns the files written.
pub fn write_map(job: &Job, db: &mut Database, path: &Path, count: usize) -> Result<Vec<PathBuf>> {
    if count == 0 {
        return Err(Error::Usage("--shards must be at least 1".into()));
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
            let t = Instant::now();
            let mut ix = template.empty_like();
            fill(&mut ix, shard)?;
            ix.database = shard.content_id();
            eprintln!(
                "index: {} lists, {} bytes of code per reference, filled in {:.1} s",
                ix.lists(),
                ix.pq_bytes(),
                t.elapsed().as_secs_f64()
            );
            indexes.push(ix);
        }
    }
    if job.pipeline.runtime.interrupt.load(std::sync::atomic::Ordering::Relaxed) {
        return Err(Error::InterruptedBefore { doing: "filling the index" });
    }
    let mut written = Vec::new();
    for (i, shard) in shards.iter().enumerate() {
        let p = if count == 1 { path.to_path_buf() } else { shard_path(path, i, count) };
        job.inputs.check(&p)?;
        let ip = index_path(&p);
        job.inputs.check(&ip)?;
        // The index first: a database is never left beside an index of its previous
        // contents (which would be refused as stale anyway).
        match indexes.get(i) {
            Some(ix) => ix.save(&ip)?,
            None if ip.exists() => std::fs::remove_file(&ip).map_err(|e| Error::io(&ip, e))?,
            None => {}
        }
        shard.save(&p)?;
        written.push(p);
    }
    Ok(written)
}

/// The index file beside a database file.
pub fn index_path(database: &Path) -> PathBuf {
    database.with_extension("camalidx")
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
    let per = db.len().div_ceil(n);
    (0..n)
        .map(|i| {
            let range = (i * per).min(db.len())..((i + 1) * per).min(db.len());
            let mut s = db.slice(range.clone());
            s.first_row = db.first_row + range.start;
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
