//! The `camal` binary: parse arguments, dispatch, map errors to exit codes.
//!
//! Exit codes: 0 success; 1 error; 2 usage error (clap's, or options that do not fit
//! the input); 3 the run finished on damaged
//! input (a truncated or corrupt log): results for the frames before the damage were
//! written; 130 interrupted by Ctrl-C (outputs finalised).

use std::process::ExitCode;
use std::sync::atomic::{AtomicI32, Ordering};

use clap::Parser;

use camal::cli::{Cli, Command, ModelCommand};
use camal::{commands, Error};

fn main() -> ExitCode {
    // The CPU was checked before main (see camal::cpu); the call keeps the check linked.
    camal::cpu::checked();
    // Like other Unix tools, end quietly when the reader of our output goes away
    // (`camal info log.mcap | head`) instead of panicking on a broken pipe.
    #[cfg(unix)]
    // SAFETY: restoring the default disposition of SIGPIPE before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    let cli = Cli::parse();
    let signal = watch_signals();
    let result = match &cli.command {
        Command::Run(a) => commands::run::run(a),
        Command::Index(a) => commands::index::run(a),
        Command::Match(a) => commands::match_::run(a),
        Command::Vocab(a) => commands::vocab::run(a),
        Command::Info(a) => commands::info::run(a),
        Command::Recover(a) => commands::recover::run(a),
        Command::Bench(a) => commands::bench::run(a),
        Command::Model(ModelCommand::Inspect(a)) => commands::inspect::run(a),
        Command::Model(ModelCommand::ExportBench(a)) => commands::inspect::export_bench(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(match e {
                Error::Damaged { .. } | Error::DamageSkipped { .. } => 3,
                // 128 + the signal, as shells report it (Ctrl-C: 130, SIGTERM: 143).
                Error::Interrupted { .. } | Error::InterruptedBefore { .. } => {
                    128 + signal.load(Ordering::SeqCst).clamp(1, 127) as u8
                }
                Error::Usage(_) => 2,
                _ => 1,
            })
        }
    }
}

/// SIGINT, SIGTERM and SIGHUP stop the sources: the pipeline drains and every output is
/// finalised. A second signal drops the frames still in flight (the outputs are still
/// closed properly); a third ends the process at once. Returns the signal received.
fn watch_signals() -> &'static AtomicI32 {
    static SIGNAL: AtomicI32 = AtomicI32::new(libc::SIGINT);
    #[cfg(unix)]
    {
        use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
        match signal_hook::iterator::Signals::new([SIGINT, SIGTERM, SIGHUP]) {
            Ok(mut signals) => {
                std::thread::spawn(move || {
                    let mut count = 0;
                    for sig in signals.forever() {
                        count += 1;
                        match count {
                            1 => {
                                SIGNAL.store(sig, Ordering::SeqCst);
                                camal::pipeline::INTERRUPTED.store(true, Ordering::SeqCst);
                                eprintln!("\ninterrupted: finishing the frames in flight (again: stop at once, outputs still closed)");
                            }
                            2 => {
                                camal::pipeline::ABANDON.store(true, Ordering::SeqCst);
                                eprintln!("\nstopping now: closing the outputs (again: quit without closing them)");
                            }
                            _ => std::process::exit(128 + sig),
                        }
                    }
                });
            }
            Err(e) => eprintln!("warning: signals will not finalise the outputs: {e}"),
        }
    }
    &SIGNAL
}
