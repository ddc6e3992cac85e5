//! `camal model inspect`: a model's layers with output shapes, parameters and FLOPs.

use std::path::Path;

use crate::cli::InspectArgs;
use crate::cnn::Model;
use crate::config::{Overrides, Pipeline};
use crate::error::{Error, Result};

/// Runs the command.
pub fn run(args: &InspectArgs) -> Result<()> {
    let model = Model::open(&args.model, Path::new("."))?;
    let (mut h, mut w) = (model.spec.input.height, model.spec.input.width);
    if let Some(s) = &args.input_size {
        let parsed = s.split_once('x').and_then(|(a, b)| Some((a.parse().ok()?, b.parse().ok()?)));
        (h, w) = parsed.ok_or_else(|| Error::Invalid(format!("--input-size {s:?}: expected HxW, e.g. 224x224")))?;
    }
    let used: Vec<String> = match &args.pipeline {
        Some(p) => Pipeline::load(p, &Overrides::default())?.layers.into_iter().map(|l| l.name).collect(),
        None => Vec::new(),
    };
    let net = model.network(h, w, &[])?;
    let layers = net.layers();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&layers).unwrap_or_default());
        return Ok(());
    }
    println!("{} ({}), input 3x{h}x{w}", model.spec.name, model.source);
    if !model.provenance.is_empty() {
        println!("{}", model.provenance);
    }
    println!("{:<14} {:<16} {:>14} {:>10} {:>12}", "layer", "type", "output", "params", "MFLOPs");
    for l in &layers {
        let mark = if used.contains(&l.name) { "  <- used" } else { "" };
        println!(
            "{:<14} {:<16} {:>14} {:>10} {:>12.2}{mark}",
            l.name,
            l.kind,
            l.shape.to_string(),
            l.params,
            l.flops as f64 / 1e6
        );
    }
    let total: u64 = layers.iter().map(|l| l.flops).sum();
    let params: usize = layers.iter().map(|l| l.params).sum();
    println!("total: {params} parameters, {:.1} MFLOPs", total as f64 / 1e6);
    Ok(())
}
