//! A gallery assembled from a catalog around the queries' priors, for the commands that
//! locate photos (`locate`, `eval --strategy neighbor`): the tiles whose centres lie within
//! the neighbour search's radius of a prior (a box around it, a little larger), from the
//! shards whose extents meet those boxes ([`crate::export::gallery::from_catalog`], a cell
//! of the overlaps counted once). A neighbour search of it ranks the same tiles with the
//! same vectors as one of the unsharded gallery, so it gives the same fix; a global search
//! would search part of the region, and the [`crate::localize::Locator`] on it refuses one.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::export::area::Area;
use crate::geo;

/// Each box reaches this much beyond the radius (and 1 m more): the circle's edge stays
/// well inside it.
const BOX_MARGIN: f64 = 0.05;

/// An assembled gallery in a folder of its own, removed when dropped.
pub struct Assembled {
    dir: PathBuf,
    /// The gallery.
    pub path: PathBuf,
    /// Tiles it holds.
    pub tiles: u64,
}

impl Drop for Assembled {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// Assembles the tiles of `catalog` within `radius_m` of each of `priors` (lat, lon) into
/// a new gallery under the system's temporary folder (`TMPDIR`).
pub fn around(catalog: &Path, priors: &[(f64, f64)], radius_m: f64) -> Result<Assembled> {
    if priors.is_empty() {
        return Err(Error::invalid(
            "db",
            catalog.display(),
            "no prior to search around",
        ));
    }
    let reach = radius_m * (1.0 + BOX_MARGIN) + 1.0;
    let boxes: Vec<geo::BBox> = priors
        .iter()
        .map(|&(lat, lon)| geo::radius_bbox(lat, lon, reach))
        .collect();
    let area = Area::from_boxes(&boxes);
    let dir = unique_dir()?;
    let mut a = Assembled {
        path: dir.join("assembled.sqlite"),
        dir,
        tiles: 0,
    };
    let copied =
        crate::export::gallery::from_catalog(catalog, &area, &a.path).map_err(|e| match e {
            Error::NotFound(_) => Error::NotFound(format!(
                "no tile of the catalog {} lies within {radius_m:.0} m of the prior{}",
                catalog.display(),
                if priors.len() == 1 { "" } else { "s" }
            )),
            e => e,
        })?;
    a.tiles = copied.tiles;
    Ok(a)
}

/// A new, empty folder of this process's under the temporary folder.
fn unique_dir() -> Result<PathBuf> {
    use std::sync::atomic::{AtomicUsize, Ordering};
    static N: AtomicUsize = AtomicUsize::new(0);
    let base = std::env::temp_dir();
    let dir = base.join(format!(
        "skyfix-assembled-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ));
    std::fs::create_dir_all(&dir).map_err(|e| Error::Output {
        path: dir.clone(),
        why: format!("cannot create a folder for the assembled gallery: {e}"),
    })?;
    Ok(dir)
}
