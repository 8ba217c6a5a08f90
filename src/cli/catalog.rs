use std::path::PathBuf;

use skyfix::catalog::{self, Catalog, CatalogOptions};
use skyfix::outfile::TempOut;
use skyfix::store::shard::short;
use skyfix::Result;

/// `skyfix catalog`
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The shard galleries (`build --plan --shard`).
    #[arg(required = true, value_name = "SHARD")]
    shards: Vec<PathBuf>,
    /// The catalog file to write (shards under its folder are recorded relative to it).
    #[arg(long, short)]
    output: PathBuf,
    /// Replace an existing catalog file.
    #[arg(long)]
    force: bool,
    /// Allow a subset of the plan's shards (reads through it see only their cells).
    #[arg(long)]
    partial: bool,
    /// Print the catalog as JSON.
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    let out = TempOut::new(&a.output, a.force)?;
    let c = catalog::make(&CatalogOptions {
        shards: a.shards.clone(),
        output: a.output.clone(),
        partial: a.partial,
    })?;
    out.commit_json(&c)?;
    if a.json {
        return super::print_json(&c);
    }
    outln!(
        "{}: plan {}, {} of {} shards, {} tiles (digest {})",
        a.output.display(),
        short(&c.plan_id),
        c.shards.len(),
        c.plan_shards,
        c.tiles,
        short(&c.digest)
    )?;
    print_shards(&c)
}

/// One line per shard: index, tiles (stored and owned), epochs, file.
pub fn print_shards(c: &Catalog) -> Result<()> {
    outln!(
        "{:>6} {:>9} {:>9} {:<14} path",
        "shard",
        "tiles",
        "owned",
        "epochs"
    )?;
    for s in &c.shards {
        outln!(
            "{:>6} {:>9} {:>9} {:<14} {}",
            s.index,
            s.tiles,
            s.owned_tiles,
            s.epochs.join(","),
            s.path
        )?;
    }
    Ok(())
}
