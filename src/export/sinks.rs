//! The three tile sinks of an export: MBTiles 1.3 and GeoPackage files (their SQL lives in
//! [`crate::store::containers`]) and an XYZ folder. Each writes into the export's temporary
//! path; the caller renames it into place when it is finished.

use std::path::{Path, PathBuf};

use super::pyramid::Sink;
use crate::error::{Error, Result};
use crate::imagery::TileFormat;
use crate::store::containers::{Gpkg, MbTiles};

impl Sink for MbTiles {
    fn put(&mut self, z: u8, x: u32, y: u32, data: &[u8]) -> Result<()> {
        MbTiles::put(self, z, x, y, data)
    }

    fn get(&mut self, z: u8, x: u32, y: u32) -> Result<Option<Vec<u8>>> {
        MbTiles::get(self, z, x, y)
    }
}

impl Sink for Gpkg {
    fn put(&mut self, z: u8, x: u32, y: u32, data: &[u8]) -> Result<()> {
        Gpkg::put(self, z, x, y, data)
    }

    fn get(&mut self, z: u8, x: u32, y: u32) -> Result<Option<Vec<u8>>> {
        Gpkg::get(self, z, x, y)
    }
}

/// A `z/x/y.ext` folder (XYZ rows, as `gdal2tiles.py --xyz`).
pub struct Xyz {
    pub dir: PathBuf,
    pub ext: &'static str,
}

impl Xyz {
    pub fn create(dir: &Path, format: TileFormat) -> Result<Xyz> {
        std::fs::create_dir_all(dir).map_err(|e| Error::Output {
            path: dir.to_path_buf(),
            why: format!("cannot create: {e}"),
        })?;
        Ok(Xyz {
            dir: dir.to_path_buf(),
            ext: format.extension(),
        })
    }

    fn file(&self, z: u8, x: u32, y: u32) -> PathBuf {
        self.dir
            .join(z.to_string())
            .join(x.to_string())
            .join(format!("{y}.{}", self.ext))
    }
}

impl Sink for Xyz {
    fn put(&mut self, z: u8, x: u32, y: u32, data: &[u8]) -> Result<()> {
        let f = self.file(z, x, y);
        let err = |e: std::io::Error| Error::Output {
            path: f.clone(),
            why: format!("cannot write: {e}"),
        };
        std::fs::create_dir_all(f.parent().expect("tile file has a folder")).map_err(err)?;
        std::fs::write(&f, data).map_err(err)
    }

    fn get(&mut self, z: u8, x: u32, y: u32) -> Result<Option<Vec<u8>>> {
        match std::fs::read(self.file(z, x, y)) {
            Ok(b) => Ok(Some(b)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(e.into()),
        }
    }
}
