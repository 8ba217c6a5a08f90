use std::path::PathBuf;

use skyfix::localize::refine::{make_features, FeaturesReport};
use skyfix::Result;

/// `skyfix features`
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Gallery database.
    #[arg(long)]
    pub db: PathBuf,
    /// Epoch to make features for (repeatable); every epoch with a mosaic when omitted.
    #[arg(long)]
    epoch: Vec<String>,
    /// Make the features anew, also where features of other settings are stored.
    #[arg(long)]
    replace: bool,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
    /// Print a JSON summary.
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    let pb = super::progress_bar(a.quiet, "features");
    let r = make_features(&a.db, &a.epoch, a.replace, &pb).map_err(pb.kept("feature blocks"))?;
    report(&r, a.json, a.quiet)
}

fn report(r: &FeaturesReport, json: bool, quiet: bool) -> Result<()> {
    if json {
        return super::print_json(r);
    }
    if quiet {
        return Ok(());
    }
    for e in &r.epochs {
        outln!(
            "{}: epoch {}: {} blocks at {:.3} m/px ({} made, {} already), {} features, {:.1} MB",
            r.db,
            e.epoch,
            e.blocks,
            e.res_m,
            e.made,
            e.existing,
            e.features,
            e.bytes as f64 / 1e6
        )?;
    }
    outln!("{:.1} s, {:.2} blocks/s", r.seconds, r.blocks_per_s)?;
    Ok(())
}
