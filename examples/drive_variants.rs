//! Writes the drive variants of a pair of aligned traverses (see `camal::variants`),
//! one folder each, with the command that evaluates it:
//!
//! ```sh
//! cargo run --release --example drive_variants -- \
//!     ../shared/data/nordland-dev/summer ../shared/data/nordland-dev/winter /tmp/variants [SEED]
//! ```

use std::path::PathBuf;

use camal::source::ImageFolder;
use camal::variants::{Kind, Variant};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    anyhow::ensure!((4..=5).contains(&args.len()), "usage: drive_variants REFERENCE_DIR QUERY_DIR OUT_DIR [SEED]");
    let (reference, query, out) = (PathBuf::from(&args[1]), PathBuf::from(&args[2]), PathBuf::from(&args[3]));
    let seed: u64 = args.get(4).map(|s| s.parse()).transpose()?.unwrap_or(1);
    let frames = ImageFolder::open(&reference)?.len().min(ImageFolder::open(&query)?.len());
    for (name, kind) in Kind::all() {
        let v = Variant::make(kind, frames, 2, seed);
        let dir = out.join(name);
        let reference_dir = v.write(&reference, &query, &dir)?;
        println!(
            "{name}: {} query frames, {} references; camal run pipelines/camal.toml --reference {} --query {} --ground-truth {} --output {}",
            v.query.len(),
            v.reference.len(),
            reference_dir.display(),
            dir.join("query").display(),
            dir.join("ground_truth.csv").display(),
            dir.join("out").display()
        );
    }
    Ok(())
}
