//! The `camal` binary: parse arguments, dispatch, map errors to exit codes.
//!
//! Exit codes: 0 success; 1 error; 2 usage error (clap's, or options that do not fit
//! the input); 3 the run finished on damaged
//! input (a truncated or corrupt log): results for the frames before the damage were
//! written; 130 interrupted by Ctrl-C (outputs finalised).

use std::process::ExitCode;
use std::sync::atomic::Ordering;

use clap::Parser;

use camal::cli::{Cli, Command, ModelCommand};
use camal::{commands, Error};

fn main() -> ExitCode {
    // Like other Unix tools, end quietly when the reader of our output goes away
    // (`camal info log.mcap | head`) instead of panicking on a broken pipe.
    #[cfg(unix)]
    // SAFETY: restoring the default disposition of SIGPIPE before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    let cli = Cli::parse();
    // Ctrl-C stops the sources; the pipeline drains and the outputs are finalised.
    let _ = ctrlc::set_handler(|| {
        if camal::pipeline::INTERRUPTED.swap(true, Ordering::SeqCst) {
            std::process::exit(130);
        }
        eprintln!("\ninterrupted: finishing the frames in flight (Ctrl-C again to quit at once)");
    });
    let result = match &cli.command {
        Command::Run(a) => commands::run::run(a),
        Command::Index(a) => commands::index::run(a),
        Command::Match(a) => commands::match_::run(a),
        Command::Vocab(a) => commands::vocab::run(a),
        Command::Info(a) => commands::info::run(a),
        Command::Bench(a) => commands::bench::run(a),
        Command::Model(ModelCommand::Inspect(a)) => commands::inspect::run(a),
        Command::Model(ModelCommand::ExportBench(a)) => commands::inspect::export_bench(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(match e {
                Error::Damaged { .. } => 3,
                Error::Interrupted { .. } | Error::InterruptedBefore { .. } => 130,
                Error::Usage(_) => 2,
                _ => 1,
            })
        }
    }
}
