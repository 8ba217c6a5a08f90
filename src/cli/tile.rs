use std::path::PathBuf;

use skyfix::store::Store;
use skyfix::{Error, Result};

/// `skyfix tile`
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Gallery database.
    #[arg(long)]
    db: PathBuf,
    /// Tile id (see `skyfix tiles`).
    #[arg(long)]
    id: i64,
    /// Output image; the format follows the extension (.png, .jpg or .webp).
    #[arg(short = 'o', long = "output")]
    output: PathBuf,
}

pub fn run(a: Args) -> Result<()> {
    let store = Store::open_read(&a.db)?;
    let (bytes, _format) = store.tile_image(a.id)?;
    let img = image::load_from_memory(&bytes)
        .map_err(|e| Error::gallery(&a.db, format!("tile {} image is corrupt: {e}", a.id)))?;
    let fmt = image::ImageFormat::from_path(&a.output).map_err(|_| Error::Output {
        path: a.output.clone(),
        why: "unknown image extension (use .png, .jpg or .webp)".into(),
    })?;
    img.save_with_format(&a.output, fmt)
        .map_err(|e| Error::Output {
            path: a.output.clone(),
            why: e.to_string(),
        })?;
    Ok(())
}
