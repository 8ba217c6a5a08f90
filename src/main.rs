//! The `skyfix` binary: parse arguments, run the library, map errors to one line and an
//! exit code (1 = failure, 2 = bad value or usage, 130 = interrupted). A closed stdout
//! (`skyfix tiles --db g | head`) ends any command quietly with 0, as in ripgrep.

mod cli;

use clap::Parser;

fn main() {
    let args = cli::Cli::parse();
    match cli::run(args) {
        Ok(()) => {}
        Err(e) if e.is_broken_pipe() => std::process::exit(0),
        Err(e) => {
            eprintln!("error: {}", cli::one_line(&e));
            std::process::exit(exit_code(&e));
        }
    }
}

/// The exit code of an error: 2 for a bad or missing value (as for a usage error), 130 for
/// an interruption, 1 otherwise.
fn exit_code(e: &skyfix::Error) -> i32 {
    use skyfix::Error;
    match e {
        Error::InvalidValue { .. } | Error::MissingValue { .. } => 2,
        Error::Interrupted | Error::InterruptedAt { .. } => 130,
        _ => 1,
    }
}
