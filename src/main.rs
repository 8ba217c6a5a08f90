//! The `skyfix` binary: parse arguments, run the library, map errors to one line and an
//! exit code (1 = failure, 2 = bad value or usage).

use clap::Parser;

fn main() {
    let cli = skyfix::cli::Cli::parse();
    if let Err(e) = skyfix::cli::run(cli) {
        eprintln!("error: {e}");
        std::process::exit(e.exit_code());
    }
}
