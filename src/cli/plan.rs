use std::path::PathBuf;

use skyfix::build::shards::{self, Plan, PlanModel, PlanOptions};
use skyfix::embed::Manifest;
use skyfix::outfile::TempOut;
use skyfix::{Error, Result};

use super::build::GridFlags;

/// `skyfix plan`
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(flatten)]
    grid: GridFlags,
    /// Side of a shard, km: the area is cut into squares of this size on a grid fixed to
    /// the gallery's own (each grows by one tile footprint on every side).
    #[arg(long, default_value_t = shards::DEFAULT_SHARD_KM)]
    shard_km: f64,
    /// The model every shard is embedded with (recorded with its identity; its time per
    /// tile is measured on a sample).
    #[arg(long)]
    model: Option<PathBuf>,
    /// The plan file to write.
    #[arg(long, short)]
    output: PathBuf,
    /// Replace an existing plan file.
    #[arg(long)]
    force: bool,
    /// Print the plan as JSON.
    #[arg(long)]
    json: bool,
    /// Write nothing: print the plan.
    #[arg(long)]
    dry_run: bool,
}

pub fn run(a: Args) -> Result<()> {
    let out = (!a.dry_run)
        .then(|| TempOut::new(&a.output, a.force))
        .transpose()?;
    let model = a.model.as_deref().map(plan_model).transpose()?;
    let o = PlanOptions {
        build: a.grid.options(&a.output, 64)?,
        shard_km: a.shard_km,
        model,
    };
    let (mut plan, sample) = shards::make(&o)?;
    if let (Some(m), false) = (&a.model, sample.is_empty()) {
        let cores = std::thread::available_parallelism().map_or(1, |c| c.get()) as f64;
        plan.add_embed_rate(super::build::time_model(m, &sample)? * cores);
    }
    if let Some(out) = out {
        out.commit_json(&plan)?;
    }
    if a.json {
        return super::print_json(&plan);
    }
    print_plan(&a, &plan)
}

/// `--model` as the plan records it: what was given, the manifest's id and its file's
/// sha256.
fn plan_model(m: &std::path::Path) -> Result<PlanModel> {
    let manifest = Manifest::from_arg(Some(m))?;
    manifest.check_file()?;
    let file_sha256 = skyfix::embed::file_sha256(&manifest.model)
        .map_err(|e| Error::model(&manifest.model, e))?;
    Ok(PlanModel {
        // A manifest path made absolute (jobs run elsewhere); a shipped model's name as is.
        spec: match m.is_file() {
            true => std::path::absolute(m).unwrap_or(m.to_path_buf()),
            false => m.to_path_buf(),
        }
        .display()
        .to_string(),
        id: manifest.id,
        file_sha256,
    })
}

fn print_plan(a: &Args, p: &Plan) -> Result<()> {
    let g = &p.build.params;
    let what = if a.dry_run { "would be" } else { "written" };
    outln!(
        "{} ({what}): plan {}, {} shards of {} km ({} cells of {} m, margin {} cells = {:.0} m), zoom {}, tile {} px",
        a.output.display(),
        skyfix::store::shard::short(&p.id),
        p.shards.len(),
        p.shard_km,
        p.build.shard_cells,
        g.spacing_m,
        p.build.margin_cells,
        p.margin_m,
        g.zoom,
        g.tile_px
    )?;
    outln!(
        "{:>6} {:>11} {:>10} {:>10}",
        "shard",
        "key",
        "cells",
        "tiles"
    )?;
    for s in &p.shards {
        outln!(
            "{:>6} {:>11} {:>10} {:>10}",
            s.index,
            format!("{},{}", s.key[0], s.key[1]),
            s.cells.iter().sum::<u64>(),
            s.tiles
        )?;
    }
    let t = &p.totals;
    let mb = t
        .disk_bytes
        .map_or("?".into(), |b| format!("{:.1}", b as f64 / 1e6));
    let h = t
        .cpu_seconds
        .map_or("?".into(), |s| format!("{:.3}", s / 3600.0));
    outln!(
        "  {} cells ({:.2}x with the margins), {} tiles at most, about {mb} MB, about {h} CPU-hours{}",
        t.cells,
        t.overlap,
        t.tiles,
        if t.embed_s_per_tile.is_some() {
            " (cut and embed)"
        } else {
            " (cut; embedding not timed without --model)"
        }
    )?;
    Ok(())
}
