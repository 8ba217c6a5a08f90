//! A gallery assembled from a catalog for the commands that locate photos (`locate`, `eval
//! --strategy neighbor`): the tiles whose centres lie within the neighbour search's radius
//! of a prior (a box around it, a little larger), from the shards whose extents meet those
//! boxes, and for the photos searched globally each of their searches' top tiles over the
//! whole region ([`top_tiles`]: every shard searched in parallel, each keeping its owned
//! cells, merged); a cell of the overlaps counted once. A neighbour search of it ranks the
//! same tiles with the same vectors as one of the unsharded gallery; a global search
//! ranks the same top tiles first (they are all there, and every other tile there is one
//! of the region's); so it gives the same fix. A fallback from a neighbour search to a
//! global one would search part of the region: the [`crate::localize::Locator`] on it
//! refuses one.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use super::Catalog;
use crate::error::{Error, Result};
use crate::export::area::Area;
use crate::export::gallery::from_catalog_where;
use crate::geo;
use crate::index::{Filter, Scan};
use crate::localize::{Assembly, Fix, LocateOptions, Locator, Prior};
use crate::store::Store;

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
    assemble(catalog, priors, radius_m, &BTreeMap::new())
}

/// [`around`], also holding `tiles` (ids by shard index).
pub fn assemble(
    catalog: &Path,
    priors: &[(f64, f64)],
    radius_m: f64,
    tiles: &BTreeMap<usize, BTreeSet<i64>>,
) -> Result<Assembled> {
    let reach = radius_m * (1.0 + BOX_MARGIN) + 1.0;
    let boxes: Vec<geo::BBox> = priors
        .iter()
        .map(|&(lat, lon)| geo::radius_bbox(lat, lon, reach))
        .collect();
    let area = (!boxes.is_empty()).then(|| Area::from_boxes(&boxes));
    let in_area = |b: &geo::BBox| area.as_ref().is_some_and(|a| a.intersects(b));
    let dir = unique_dir()?;
    let mut a = Assembled {
        path: dir.join("assembled.sqlite"),
        dir,
        tiles: 0,
    };
    let copied = from_catalog_where(
        catalog,
        |s| in_area(&s.bbox) || tiles.contains_key(&s.index),
        |s, t| {
            tiles.get(&s.index).is_some_and(|ids| ids.contains(&t.id))
                || area.as_ref().is_some_and(|a| a.contains(t.lat, t.lon))
        },
        &a.path,
    )
    .map_err(|e| match e {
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

/// Assembles every tile of `catalog` (each cell from its owner): what an evaluation that
/// ranks the whole region needs.
pub fn whole(catalog: &Path) -> Result<Assembled> {
    let dir = unique_dir()?;
    let mut a = Assembled {
        path: dir.join("assembled.sqlite"),
        dir,
        tiles: 0,
    };
    a.tiles = from_catalog_where(catalog, |_| true, |_, _| true, &a.path)?.tiles;
    Ok(a)
}

/// The tiles of `cat` that `searches` (vector, filter, depth) rank first, by shard index:
/// each search's top tiles over the whole region (model `model_id`).
pub fn top_tiles(
    cat: &Catalog,
    searches: &[(Vec<f32>, Filter, usize)],
    model_id: &str,
) -> Result<BTreeMap<usize, BTreeSet<i64>>> {
    let asked: Vec<(&[f32], &Filter, usize)> = searches
        .iter()
        .map(|(q, f, n)| (q.as_slice(), f, *n))
        .collect();
    let mut out: BTreeMap<usize, BTreeSet<i64>> = BTreeMap::new();
    for hits in cat.search_many(&asked, model_id, Scan::Exact)? {
        for h in hits {
            out.entry(h.shard).or_default().insert(h.id);
        }
    }
    Ok(out)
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

/// Locates photos one at a time through a catalog (the frames of a track or a server):
/// for each, the tiles its search needs (around its prior, or its global searches' top
/// tiles) are assembled and the locator switched to them ([`Locator::switch_gallery`]).
pub struct CatalogFrames {
    cat: Catalog,
    catalog: PathBuf,
    current: Option<Assembled>,
}

impl CatalogFrames {
    /// The frames of `catalog`, and a locator on its first shard (its model, or `model`'s
    /// manifest) that [`CatalogFrames::locate`] moves from assembly to assembly.
    pub fn open(catalog: &Path, model: Option<&Path>) -> Result<(CatalogFrames, Locator)> {
        let cat = Catalog::load(catalog)?;
        let first = cat
            .shards
            .first()
            .ok_or_else(|| Error::input(catalog, "lists no shards"))?;
        let mut loc = Locator::open(&cat.open(first)?, model)?;
        loc.scales = cat.gallery_scales()?;
        let frames = CatalogFrames {
            cat,
            catalog: catalog.to_path_buf(),
            current: None,
        };
        Ok((frames, loc))
    }

    /// The catalog's path and its tiles (each cell once).
    pub fn about(&self) -> (&Path, u64) {
        (&self.catalog, self.cat.tiles)
    }

    /// Locates the photo at `path` with `loc` as [`Locator::locate`] does on the unsharded
    /// gallery.
    pub fn locate(
        &mut self,
        loc: &mut Locator,
        path: &Path,
        prior: Option<Prior>,
        o: &LocateOptions,
    ) -> Result<Fix> {
        for e in &o.epochs {
            if !self.cat.epochs.contains(e) {
                let has = self.cat.epochs.join(", ");
                return Err(Error::invalid("epoch", e, format!("the catalog has {has}")));
            }
        }
        let p = loc.prepare_for(path, o)?;
        let around = Locator::prior_for(&p.meta, prior, o);
        let mut tiles = BTreeMap::new();
        if Locator::searches_globally(o, around.as_ref()) {
            let searches = loc.global_searches(&p, o, 0)?;
            tiles = top_tiles(&self.cat, &searches, &loc.index.model)?;
        }
        let (priors, radius) = match around.filter(|_| tiles.is_empty()) {
            Some(pr) => (vec![(pr.lat, pr.lon)], pr.radius_m),
            None => (Vec::new(), o.radius_m),
        };
        let global = !tiles.is_empty();
        match self.switch(loc, &priors, radius, &tiles, global) {
            Ok(()) => {
                let fix = loc.locate(path, prior, o);
                if fix.is_ok() || !loc.fallback_refused.get() {
                    return fix;
                }
            }
            // No tile in the window: the search falls back to a global one.
            Err(Error::NotFound(_)) if !global => {}
            Err(e) => return Err(e),
        }
        // The neighbour search falls back to a global one: the window's tiles and that
        // search's top tiles, and once more.
        let searches = loc.global_searches(&p, o, 0)?;
        let tiles = top_tiles(&self.cat, &searches, &loc.index.model)?;
        self.switch(loc, &priors, radius, &tiles, true)?;
        loc.locate(path, prior, o)
    }

    /// Moves `loc` to a new assembly of `priors`' windows and `tiles`.
    fn switch(
        &mut self,
        loc: &mut Locator,
        priors: &[(f64, f64)],
        radius: f64,
        tiles: &BTreeMap<usize, BTreeSet<i64>>,
        fallback: bool,
    ) -> Result<()> {
        let a = assemble(&self.catalog, priors, radius, tiles)?;
        loc.switch_gallery(&Store::open_read(&a.path)?)?;
        loc.assembled_from = Some(Assembly {
            catalog: self.catalog.clone(),
            global: !tiles.is_empty(),
            fallback,
        });
        // The last assembly goes, now that the locator has left it.
        self.current = Some(a);
        Ok(())
    }
}
