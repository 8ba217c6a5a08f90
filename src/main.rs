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
            std::process::exit(e.exit_code());
        }
    }
}
