use std::path::PathBuf;

use skyfix::outfile::write_atomic;
use skyfix::store::Store;
use skyfix::{Error, Result};

/// `skyfix tile`
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Gallery database.
    #[arg(long)]
    pub db: PathBuf,
    /// Tile id (see `skyfix tiles`).
    #[arg(long)]
    id: i64,
    /// Output image; the format follows the extension (.png, .jpg or .webp).
    #[arg(short = 'o', long = "out", alias = "output", value_name = "OUT")]
    output: PathBuf,
}

pub fn run(a: Args) -> Result<()> {
    skyfix::outfile::distinct(&[("output", &a.output)], &[("db", &a.db)])?;
    let store = Store::open_read(&a.db)?;
    let (bytes, _format) = store.tile_image(a.id)?;
    let img = skyfix::imagery::decode(&bytes)
        .map_err(|e| Error::corrupt(&a.db, format!("tile {} image is corrupt: {e}", a.id)))?;
    let fmt = image::ImageFormat::from_path(&a.output).map_err(|_| Error::Output {
        path: a.output.clone(),
        why: "unknown image extension (use .png, .jpg or .webp)".into(),
    })?;
    let mut encoded = std::io::Cursor::new(Vec::new());
    img.write_to(&mut encoded, fmt).map_err(|e| Error::Output {
        path: a.output.clone(),
        why: e.to_string(),
    })?;
    // Whole or not at all: a full disk leaves no empty or partial file behind.
    write_atomic(&a.output, encoded.get_ref())
}
