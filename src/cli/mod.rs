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
mod catalog;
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
mod plan;
mod search;
mod serve;
mod shell;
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
    #[command(
        after_help = "Examples:\n  skyfix build --db g.sqlite --mosaic ortho.tif@2016 --zoom auto --model default\n  skyfix build --db g.sqlite --mosaic naip_2014.tif@2014 --spacing-m 25 --dry-run"
    )]
    Build(build::Args),
    /// Cut an area into shards that separate jobs build (`build --plan --shard`).
    #[command(
        after_help = "Examples:\n  skyfix plan --mosaic naip_2019.tif@2019 --mosaic naip_2022.tif@2022 --shard-km 2 -o plan.json\n  skyfix build --plan plan.json --shard 0 --db shards/0.sqlite"
    )]
    Plan(plan::Args),
    /// Check a plan's shards and record them in one catalog that read commands accept.
    #[command(
        after_help = "Examples:\n  skyfix catalog -o region.catalog shards/*.sqlite\n  skyfix info --db region.catalog"
    )]
    Catalog(catalog::Args),
    /// Show what a gallery holds: epochs, scales, zoom, tile counts, bounding box.
    #[command(
        after_help = "Examples:\n  skyfix info --db g.sqlite\n  skyfix info --db g.sqlite --json"
    )]
    Info(info::Args),
    /// List tiles, one line each (one JSON object per line with --json).
    #[command(
        after_help = "Examples:\n  skyfix tiles --db g.sqlite --epoch 2016 --scale 1 | head"
    )]
    Tiles(tiles::Args),
    /// Write one tile's image to a file.
    #[command(after_help = "Examples:\n  skyfix tile --db g.sqlite --id 42 -o tile42.png")]
    Tile(tile::Args),
    /// Compute the embeddings a gallery is missing (resumable).
    #[command(after_help = "Examples:\n  skyfix embed --db g.sqlite --model default")]
    Embed(embed::Args),
    /// Make the refinement features of a gallery's epochs from their mosaics (resumable):
    /// refinement then reads them instead of cutting and describing windows.
    #[command(after_help = "Examples:\n  skyfix features --db g.sqlite")]
    Features(features::Args),
    /// Fit an embedding to the region on the gallery's own epochs (cross-epoch search).
    #[command(after_help = "Examples:\n  skyfix adapt --db g.sqlite --epoch 2009 --epoch 2014")]
    Adapt(adapt::Args),
    /// Nearest-feature lookup: the tiles most similar to an image or a tile.
    #[command(
        after_help = "Examples:\n  skyfix search --db g.sqlite --image photo.jpg --k 5\n  skyfix search --db g.sqlite --tile 42 --near 46.80,-92.10 --radius-m 500"
    )]
    Search(search::Args),
    /// Nearest-coordinate lookup: the tiles nearest to a position.
    #[command(
        after_help = "Examples:\n  skyfix near --db g.sqlite --lat 46.80 --lon -92.10 --k 3"
    )]
    Near(near::Args),
    /// Position of UAV photos from the gallery (GNSS-free).
    #[command(
        after_help = "Examples:\n  skyfix locate --db g.sqlite DJI_0018.JPG\n  skyfix locate --db g.sqlite frame.jpg --near 46.80,-92.10 --altitude-m 80 --hfov-deg 73.7 --json"
    )]
    Locate(locate::Args),
    /// Track a flight: fixes in capture order with a motion prior.
    #[command(
        after_help = "Examples:\n  skyfix track --db g.sqlite --flight photos/ > track.geojson"
    )]
    Track(track::Args),
    /// Onboard server: model and gallery loaded once, frames located as they come (HTTP,
    /// a camera folder), fixes to the flight controller over MAVLink.
    #[command(
        after_help = "Examples:\n  skyfix serve --db g.sqlite --mavlink udpout:127.0.0.1:14550\n  curl -F image=@frame.jpg http://127.0.0.1:8080/locate"
    )]
    Serve(serve::Args),
    /// Locate a finished flight and write its positions: CSV, ODM geo.txt, EXIF copies.
    #[command(
        after_help = "Examples:\n  skyfix geotag --db g.sqlite --flight photos/ --csv positions.csv --odm-geo geo.txt"
    )]
    Geotag(geotag::Args),
    /// Measure a gallery + model + strategy on queries with truth (R@K, AP, SDM@K, MA@K).
    #[command(
        after_help = "Examples:\n  skyfix eval --db g.sqlite --queries q/queries.csv --headings q/headings.csv --known-headings"
    )]
    Eval(eval::Args),
    /// Cut an evaluation set of query squares (and their truth) from a newer mosaic.
    #[command(
        after_help = "Examples:\n  skyfix cut-queries --mosaic naip_2020.tif --db g.sqlite --n 40 -o q"
    )]
    CutQueries(cut::Args),
    /// Import a dataset's pre-cut satellite gallery (DenseUAV).
    #[command(
        after_help = "Examples:\n  skyfix import denseuav --root DenseUAV --db dense.sqlite --model default"
    )]
    Import(import::Args),
    /// Cut what a flight needs out of a gallery: MBTiles, GeoPackage, XYZ, onboard gallery.
    #[command(
        after_help = "Examples:\n  skyfix export --db g.sqlite --format mbtiles -o area.mbtiles\n  skyfix export --db g.sqlite --route flight.geojson --format gallery -o onboard.sqlite"
    )]
    Export(export::Args),
    /// Print a shell completion script (bash, zsh, fish, elvish, powershell).
    #[command(after_help = "Examples:\n  skyfix completions bash > /etc/bash_completion.d/skyfix")]
    Completions(shell::CompletionsArgs),
    /// Print the man page (roff), or write one page per command into a folder.
    #[command(
        after_help = "Examples:\n  skyfix man | man -l -\n  skyfix man --out-dir /usr/local/share/man/man1"
    )]
    Man(shell::ManArgs),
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
        Command::Plan(a) => plan::run(a),
        Command::Catalog(a) => catalog::run(a),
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
        Command::Completions(a) => shell::completions(a),
        Command::Man(a) => shell::man(a),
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
            Command::Completions(_) | Command::Man(_) | Command::Plan(_) | Command::Catalog(_) => {
                std::path::Path::new("")
            }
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

/// A progress bar on stderr when it is a terminal and not `quiet`, hidden otherwise. It
/// draws nothing until its work has a size (no "0/0" flash) and restarts at each phase.
pub struct Bar {
    pb: indicatif::ProgressBar,
    visible: bool,
}

impl skyfix::progress::Progress for Bar {
    fn start(&self, total: u64) {
        self.show(total);
        self.pb.set_length(total);
    }

    fn phase(&self, name: &'static str, total: u64) {
        self.pb.set_message(name);
        self.pb.set_position(0);
        self.pb.reset_eta();
        self.pb.reset_elapsed();
        self.start(total);
    }

    fn advance(&self, n: u64) {
        self.pb.inc(n);
    }

    fn finish(&self) {
        self.pb.finish_and_clear();
    }
}

impl Bar {
    /// Draws on stderr from now on: a bar for counted work, a spinner for a phase of
    /// unknown length.
    fn show(&self, total: u64) {
        if !self.visible {
            return;
        }
        let template = if total == 0 {
            "{msg:>8} {spinner} {elapsed}"
        } else {
            "{msg:>8} [{bar:40}] {pos}/{len} {rate} eta {eta}"
        };
        self.pb.set_style(bar_style(template));
        if self.pb.is_hidden() {
            self.pb
                .set_draw_target(indicatif::ProgressDrawTarget::stderr());
        }
        // A spinner turns on its own; a bar moves with its work.
        if total == 0 {
            self.pb
                .enable_steady_tick(std::time::Duration::from_millis(200));
        } else {
            self.pb.disable_steady_tick();
        }
    }

    /// An interruption of resumable work as how much of it is done (the bar's position: a
    /// build or embedding commits everything it counted before it stops); other errors
    /// unchanged.
    pub fn kept(&self, what: &'static str) -> impl FnOnce(skyfix::Error) -> skyfix::Error + '_ {
        move |e| match e {
            skyfix::Error::Interrupted => skyfix::Error::InterruptedAt {
                done: self.pb.position(),
                total: self.pb.length().unwrap_or(0),
                what,
            },
            e => e,
        }
    }
}

/// The bar's look; `{rate}` is steps per second to one decimal.
fn bar_style(template: &str) -> indicatif::ProgressStyle {
    indicatif::ProgressStyle::with_template(template)
        .expect("valid template")
        .with_key(
            "rate",
            |s: &indicatif::ProgressState, w: &mut dyn std::fmt::Write| {
                let _ = write!(w, "{:.1}/s", s.per_sec());
            },
        )
        .progress_chars("=> ")
}

pub fn progress_bar(quiet: bool, what: &'static str) -> Bar {
    let pb = indicatif::ProgressBar::hidden();
    pb.set_message(what);
    Bar {
        pb,
        visible: !quiet && std::io::stderr().is_terminal(),
    }
}

/// Prints one value as a JSON line on stdout.
pub fn print_json<T: serde::Serialize>(v: &T) -> Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    // From keeps the kind of an I/O error (a closed pipe) that serde_json passes through.
    let v = skyfix::json::to_value(v).map_err(std::io::Error::from)?;
    serde_json::to_writer(&mut out, &v).map_err(std::io::Error::from)?;
    writeln!(out)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::Cli;
    use clap::{CommandFactory, Parser};

    /// Every example in a command's `--help` parses as that command line (up to a pipe or
    /// a redirection), so the examples cannot name a flag that does not exist.
    #[test]
    fn help_examples_parse() {
        let cmd = Cli::command();
        let mut n = 0;
        for sub in cmd.get_subcommands() {
            let help = sub
                .get_after_help()
                .map(|h| h.to_string())
                .unwrap_or_default();
            assert!(
                help.starts_with("Examples:"),
                "{} has no examples",
                sub.get_name()
            );
            for line in help
                .lines()
                .filter_map(|l| l.trim().strip_prefix("skyfix "))
            {
                let words = line.split(['|', '>']).next().unwrap().split_whitespace();
                let argv: Vec<&str> = std::iter::once("skyfix").chain(words).collect();
                if let Err(e) = Cli::try_parse_from(&argv) {
                    panic!("{argv:?}: {e}");
                }
                n += 1;
            }
        }
        assert!(n >= 20, "{n} examples");
    }

    #[test]
    fn old_spellings_still_parse() {
        for argv in [
            &["skyfix", "adapt", "--db", "g", "--epochs", "a,b"][..],
            &[
                "skyfix", "tile", "--db", "g", "--id", "1", "--output", "t.png",
            ],
            &["skyfix", "serve", "--db", "g", "--track-window-m", "80"],
            &[
                "skyfix",
                "cut-queries",
                "--mosaic",
                "m.tif",
                "--heading-deg",
                "90",
                "-o",
                "q",
            ],
        ] {
            Cli::try_parse_from(argv).unwrap_or_else(|e| panic!("{argv:?}: {e}"));
        }
    }
}
