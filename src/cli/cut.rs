use std::path::PathBuf;

use skyfix::eval::cut::{self, CutOptions, Heading};
use skyfix::Result;

/// `skyfix cut-queries`
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The (newer) mosaic to cut the queries from.
    #[arg(long)]
    mosaic: PathBuf,
    /// A gallery: queries fall inside its tiles' area, with its tile width as footprint.
    #[arg(long)]
    pub db: Option<PathBuf>,
    /// Number of queries.
    #[arg(long, default_value_t = 40)]
    n: usize,
    /// Ground side of each query square, metres (default: the gallery's scale-1 tile width).
    #[arg(long)]
    footprint_m: Option<f64>,
    /// Side of each query image, pixels.
    #[arg(long, default_value_t = 224)]
    px: u32,
    /// Heading of the queries' top edges: random, north, or degrees clockwise from north.
    #[arg(
        long,
        alias = "heading-deg",
        default_value = "random",
        allow_hyphen_values = true
    )]
    heading: String,
    /// Seed of the random positions and headings.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Distance the squares keep from the edge of the area, metres.
    #[arg(long, default_value_t = 0.0)]
    margin_m: f64,
    /// A colour that also counts as no-data, R,G,B.
    #[arg(long, value_name = "R,G,B")]
    fill_rgb: Option<String>,
    /// Output folder (must not exist): q0001.jpg..., queries.csv, headings.csv.
    #[arg(short, long)]
    out: PathBuf,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
    /// Print a JSON summary.
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    let db =
        a.db.as_ref()
            .map_or("GALLERY".to_string(), |d| d.display().to_string());
    let o = CutOptions {
        mosaic: a.mosaic,
        db: a.db,
        n: a.n,
        footprint_m: a.footprint_m,
        px: a.px,
        heading: Heading::parse(&a.heading)?,
        seed: a.seed,
        margin_m: a.margin_m,
        fill_rgb: a
            .fill_rgb
            .as_deref()
            .map(super::build::parse_rgb)
            .transpose()?,
        out: a.out,
    };
    let r = cut::cut_queries(&o, &super::progress_bar(a.quiet, "cut"))?;
    if a.json {
        return super::print_json(&r);
    }
    if !a.quiet {
        outln!(
            "{}: {} queries of {:.1} m ({} px) from {} ({} drawn), {:.1} s",
            r.out,
            r.queries,
            r.footprint_m,
            r.px,
            r.mosaic,
            r.drawn,
            r.seconds
        )?;
        outln!(
            "evaluate with: skyfix eval --db {db} --queries {0}/queries.csv --headings {0}/headings.csv --known-headings --footprint-m {1:.3}",
            r.out, r.footprint_m
        )?;
        outln!("  (without a compass: --rotations 8 instead of --known-headings)")?;
    }
    Ok(())
}
