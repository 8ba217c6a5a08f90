//! Command-line interface: one file per subcommand, on top of the library. Each returns the
//! library's errors; `main` turns them into one `error: ...` line and an exit code.

/// `println!` that returns the write's error instead of panicking, so a closed stdout
/// (`skyfix info | head`) ends the command quietly (see `main`).
macro_rules! outln {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        writeln!(std::io::stdout().lock(), $($arg)*)
    }};
}

mod adapt;
mod build;
mod common;
mod cut;
mod embed;
mod eval;
mod export;
mod features;
mod geotag;
mod import;
mod info;
mod locate;
mod near;
mod output;
mod search;
mod serve;
mod tile;
mod tiles;
mod track;

use std::io::IsTerminal;

use clap::builder::{PossibleValuesParser, TypedValueParser};
use clap::{Parser, Subcommand};

use skyfix::named::Named;
use skyfix::Result;

/// GNSS-free UAV positioning against satellite tile galleries.
#[derive(Debug, Parser)]
#[command(name = "skyfix", version, about, propagate_version = true)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Cut multi-scale, multi-epoch tiles from mosaics into a gallery database.
    Build(build::Args),
    /// Show what a gallery holds: epochs, scales, zoom, tile counts, bounding box.
    Info(info::Args),
    /// List tiles, one line each (one JSON object per line with --json).
    Tiles(tiles::Args),
    /// Write one tile's image to a file.
    Tile(tile::Args),
    /// Compute the embeddings a gallery is missing (resumable).
    Embed(embed::Args),
    /// Make the refinement features of a gallery's epochs from their mosaics (resumable):
    /// refinement then reads them instead of cutting and describing windows.
    Features(features::Args),
    /// Fit an embedding to the region on the gallery's own epochs (cross-epoch search).
    Adapt(adapt::Args),
    /// Nearest-feature lookup: the tiles most similar to an image or a tile.
    Search(search::Args),
    /// Nearest-coordinate lookup: the tiles nearest to a position.
    Near(near::Args),
    /// Position of UAV photos from the gallery (GNSS-free).
    Locate(locate::Args),
    /// Track a flight: fixes in capture order with a motion prior.
    Track(track::Args),
    /// Onboard server: model and gallery loaded once, frames located as they come (HTTP,
    /// a camera folder), fixes to the flight controller over MAVLink.
    Serve(serve::Args),
    /// Locate a finished flight and write its positions: CSV, ODM geo.txt, EXIF copies.
    Geotag(geotag::Args),
    /// Measure a gallery + model + strategy on queries with truth (R@K, AP, SDM@K, MA@K).
    Eval(eval::Args),
    /// Cut an evaluation set of query squares (and their truth) from a newer mosaic.
    CutQueries(cut::Args),
    /// Import a dataset's pre-cut satellite gallery (DenseUAV).
    Import(import::Args),
    /// Cut what a flight needs out of a gallery: MBTiles, GeoPackage, XYZ, onboard gallery.
    Export(export::Args),
}

/// Runs the parsed command.
pub fn run(cli: Cli) -> Result<()> {
    if matches!(
        cli.command,
        Command::Build(_)
            | Command::Embed(_)
            | Command::Features(_)
            | Command::Import(_)
            | Command::Export(_)
            | Command::CutQueries(_)
            | Command::Adapt(_)
            | Command::Serve(_)
    ) {
        stop_on_ctrl_c();
    }
    let db = cli.command.db().to_path_buf();
    let result = match cli.command {
        Command::Build(a) => build::run(a),
        Command::Info(a) => info::run(a),
        Command::Tiles(a) => tiles::run(a),
        Command::Tile(a) => tile::run(a),
        Command::Embed(a) => embed::run(a),
        Command::Features(a) => features::run(a),
        Command::Adapt(a) => adapt::run(a),
        Command::Search(a) => search::run(a),
        Command::Near(a) => near::run(a),
        Command::Locate(a) => locate::run(a),
        Command::Track(a) => track::run(a),
        Command::Serve(a) => serve::run(a),
        Command::Geotag(a) => geotag::run(a),
        Command::Eval(a) => eval::run(a),
        Command::CutQueries(a) => cut::run(a),
        Command::Import(a) => import::run(a),
        Command::Export(a) => export::run(a),
    };
    result.map_err(|e| e.naming_gallery(&db))
}

impl Command {
    /// The gallery the command reads or writes (its `--db`).
    fn db(&self) -> &std::path::Path {
        match self {
            Command::Build(a) => &a.db,
            Command::Info(a) => &a.db,
            Command::Tiles(a) => &a.db,
            Command::Tile(a) => &a.db,
            Command::Embed(a) => &a.db,
            Command::Features(a) => &a.db,
            Command::Search(a) => &a.db,
            Command::Near(a) => &a.db,
            Command::Locate(a) => &a.q.db,
            Command::Track(a) => &a.f.q.db,
            Command::Serve(a) => &a.q.db,
            Command::Geotag(a) => &a.f.q.db,
            Command::Eval(a) => &a.db,
            Command::Adapt(a) => &a.db,
            Command::CutQueries(a) => a.db.as_deref().unwrap_or(std::path::Path::new("")),
            Command::Import(a) => a.db(),
            Command::Export(a) => &a.db,
        }
    }
}

/// Long writes stop at their next batch boundary on the first Ctrl-C (or SIGTERM), commit
/// what is done and exit 130; a second one ends the process at once.
fn stop_on_ctrl_c() {
    use signal_hook::consts::{SIGINT, SIGTERM};
    let flag = skyfix::interrupt::flag();
    for sig in [SIGINT, SIGTERM] {
        // Registration only fails for signals that cannot be caught; these two can.
        let _ = signal_hook::flag::register_conditional_shutdown(sig, 130, flag.clone());
        let _ = signal_hook::flag::register(sig, flag.clone());
    }
}

/// An error as one line: messages from below (ONNX Runtime, GDAL) may span several.
pub fn one_line(e: &impl std::fmt::Display) -> String {
    skyfix::error::one_line(e)
}

/// A clap value parser for a library enum: its names are the possible values.
pub fn named<T: Named + Clone + Send + Sync>() -> impl TypedValueParser<Value = T> {
    PossibleValuesParser::new(T::ALL.iter().map(|v| v.name()))
        .map(|s| T::from_name(&s).expect("one of the possible values"))
}

/// A progress bar on stderr when it is a terminal and not `quiet`, hidden otherwise.
pub struct Bar(indicatif::ProgressBar);

impl skyfix::progress::Progress for Bar {
    fn start(&self, total: u64) {
        self.0.set_length(total);
    }

    fn advance(&self, n: u64) {
        self.0.inc(n);
    }

    fn finish(&self) {
        self.0.finish_and_clear();
    }
}

pub fn progress_bar(quiet: bool, what: &str) -> Bar {
    if quiet || !std::io::stderr().is_terminal() {
        return Bar(indicatif::ProgressBar::hidden());
    }
    let pb = indicatif::ProgressBar::new(0);
    pb.set_style(
        indicatif::ProgressStyle::with_template(
            "{msg:>8} [{bar:40}] {pos}/{len} {per_sec} eta {eta}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    Bar(pb)
}

/// Prints one value as a JSON line on stdout.
pub fn print_json<T: serde::Serialize>(v: &T) -> Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    // From keeps the kind of an I/O error (a closed pipe) that serde_json passes through.
    serde_json::to_writer(&mut out, v).map_err(std::io::Error::from)?;
    writeln!(out)?;
    Ok(())
}
