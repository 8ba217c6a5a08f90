//! The `skyfix` binary: parse arguments, run the library, map errors to one line and an
//! exit code (1 = failure, 2 = bad value or usage, 130 = interrupted).

mod cli;

use clap::Parser;

fn main() {
    let args = cli::Cli::parse();
    if let Err(e) = cli::run(args) {
        eprintln!("error: {e}");
        std::process::exit(e.exit_code());
    }
}
