//! `camal model inspect`: a model's layers with output shapes, parameters and FLOPs.

use std::path::Path;

use crate::cli::{ExportBenchArgs, InspectArgs};
use crate::cnn::caffe;
use crate::cnn::model::ModelRef;
use crate::cnn::Model;
use crate::config::PipelineSettings;
use crate::error::{Error, Result};

/// The model to list: a Caffe model's files, the named model, or (for the default name
/// with `--pipeline`) the pipeline's model, as architecture only when its Caffe weights
/// are not there.
fn model(args: &InspectArgs, pipeline: Option<&PipelineSettings>) -> Result<Model> {
    if let Some(files) = caffe::inspect_files(&args.model, args.prototxt.as_deref())? {
        return Model::caffe(&files, Path::new(""));
    }
    match pipeline {
        Some(p) if args.model == crate::cnn::model::DEFAULT_MODEL_NAME => match &p.model {
            ModelRef::Caffe(files) => {
                let mut files = files.clone();
                if let Some(w) = files.weights.as_ref().map(|w| p.base.join(w)).filter(|w| !w.is_file()) {
                    eprintln!("note: {} not found; listing the architecture only", w.display());
                    files.weights = None;
                }
                Model::caffe(&files, &p.base)
            }
            m => Model::open(m, &p.base),
        },
        _ => Model::open(&args.model, Path::new(".")),
    }
}

/// Runs the command.
pub fn run(args: &InspectArgs) -> Result<()> {
    let pipeline = args.pipeline.as_ref().map(|p| PipelineSettings::load(p)).transpose()?;
    let model = model(args, pipeline.as_ref())?;
    let (mut h, mut w) = (model.spec.input.height, model.spec.input.width);
    if let Some(s) = &args.input_size {
        let parsed = s.split_once('x').and_then(|(a, b)| Some((a.parse().ok()?, b.parse().ok()?)));
        (h, w) = parsed.ok_or_else(|| Error::Usage(format!("--input-size {s:?}: expected HxW, e.g. 224x224")))?;
    }
    let used: Vec<String> = match pipeline {
        Some(p) => p.layers.into_iter().map(|l| l.name).collect(),
        None => Vec::new(),
    };
    // Built as a pipeline builds it, with every layer no other layer reads (and every
    // layer the pipeline reads) asked for: every layer is listed, and the layers fused
    // into the next one show as they run.
    let read: std::collections::HashSet<&str> =
        model.spec.layers.iter().flat_map(|l| l.inputs.iter().map(String::as_str)).collect();
    let mut outputs: Vec<String> =
        model.spec.layers.iter().filter(|l| !read.contains(l.name.as_str())).map(|l| l.name.clone()).collect();
    outputs.extend(used.iter().filter(|u| !outputs.contains(u)).cloned().collect::<Vec<_>>());
    let net = model.network(h, w, &outputs)?;
    let layers = net.layers();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&layers).unwrap_or_default());
        return Ok(());
    }
    println!("{} ({}), input 3x{h}x{w}", model.spec.name, model.source);
    if !model.provenance.is_empty() {
        println!("{}", model.provenance);
    }
    println!("{:<14} {:<16} {:>14} {:>10} {:>12}  kernel", "layer", "type", "output", "params", "MFLOPs");
    for l in &layers {
        let mark = if used.contains(&l.name) { "  <- used" } else { "" };
        let kernel = l.fused_into.as_ref().map_or(l.kernel.unwrap_or("").to_string(), |n| format!("in {n}"));
        let line = format!(
            "{:<14} {:<16} {:>14} {:>10} {:>12.2}  {kernel}{mark}",
            l.name,
            l.kind,
            l.shape.to_string(),
            l.params,
            l.flops as f64 / 1e6,
        );
        println!("{}", line.trim_end());
    }
    let skipped: Vec<String> = model.not_computed().into_iter().map(|(n, k)| format!("{n} ({k})")).collect();
    if !skipped.is_empty() {
        println!("not computed: {}", skipped.join(", "));
    }
    let total: u64 = layers.iter().map(|l| l.flops).sum();
    let params: usize = layers.iter().map(|l| l.params).sum();
    println!("total: {params} parameters, {:.1} MFLOPs", total as f64 / 1e6);
    Ok(())
}

/// `camal model export-bench`: the benchmark's HybridNet network as a model file.
pub fn export_bench(args: &ExportBenchArgs) -> Result<()> {
    let spec = crate::cnn::zoo::hybridnet();
    let weights = crate::cnn::zoo::RandomWeights::new(&spec, crate::cnn::zoo::BENCH_SEED);
    let provenance = format!(
        "camal {} model export-bench: the HybridNet architecture (CaffeNet to conv4) with the seeded random weights of camal bench (seed {}); not a trained model.",
        env!("CARGO_PKG_VERSION"),
        crate::cnn::zoo::BENCH_SEED
    );
    weights.model_file(&spec, &provenance).write(&args.output)?;
    eprintln!("wrote {}", args.output.display());
    Ok(())
}
