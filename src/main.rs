//! The `camal` binary: parse arguments, dispatch, map errors to exit codes.

use std::process::ExitCode;

use clap::Parser;

use camal::cli::{Cli, Command, ModelCommand};
use camal::commands;

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Run(a) => commands::run::run(a),
        Command::Index(a) => commands::index::run(a),
        Command::Match(a) => commands::match_::run(a),
        Command::Vocab(a) => commands::vocab::run(a),
        Command::Model(ModelCommand::Inspect(a)) => commands::inspect::run(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(1)
        }
    }
}
