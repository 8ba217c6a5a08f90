use std::io::Write;
use std::path::PathBuf;

use skyfix::store::{Store, TileFilter};
use skyfix::Result;

/// `skyfix tiles`
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Gallery database.
    #[arg(long)]
    pub db: PathBuf,
    /// Only this epoch.
    #[arg(long)]
    epoch: Option<String>,
    /// Only this scale.
    #[arg(long)]
    scale: Option<f64>,
    /// One JSON object per line.
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    if let Some(s) = a.scale {
        skyfix::value::positive("scale", s)?;
    }
    let store = Store::open_read(&a.db)?;
    store.check_epochs(a.epoch.as_slice())?;
    let filter = TileFilter {
        epoch: a.epoch,
        scale: a.scale,
    };
    let mut out = std::io::BufWriter::new(std::io::stdout().lock());
    if !a.json {
        writeln!(
            out,
            "{:>8} {:<10} {:>5} {:>12} {:>13} {:>8} {:>4} {:>17}",
            "id", "epoch", "scale", "lat", "lon", "width_m", "px", "z/x/y"
        )?;
    }
    let res = store.for_each_tile(&filter, |t| {
        if a.json {
            let v = skyfix::json::to_value(&t).map_err(std::io::Error::from)?;
            serde_json::to_writer(&mut out, &v).map_err(std::io::Error::from)?;
            writeln!(out)?;
        } else {
            writeln!(
                out,
                "{:>8} {:<10} {:>5} {:>12.7} {:>13.7} {:>8.2} {:>4} {:>17}",
                t.id,
                t.epoch,
                t.scale,
                t.lat,
                t.lon,
                t.width_m,
                t.px,
                format!("{}/{}/{}", t.z, t.x, t.y)
            )?;
        }
        Ok(())
    });
    // A closed pipe (`| head`) ends the listing quietly (see `main`).
    res?;
    Ok(out.flush()?)
}
