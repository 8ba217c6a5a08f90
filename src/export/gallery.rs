//! The onboard flight gallery: a skyfix database holding only the tiles whose centres lie in
//! the area (every epoch and scale) and their embeddings, with the tile ids, parameters and
//! models of the region gallery, so `locate`/`track` give the same answers inside it.

use std::path::Path;

use super::area::Area;
use crate::catalog::{Catalog, CatalogShard};
use crate::error::{Error, Result};
use crate::store::copy::{copy_tiles, merge_tiles};
pub use crate::store::Copied;
use crate::store::Store;
use crate::store::TileCell;

/// Copies the part of `src` inside `area` into a new gallery at `tmp`.
pub fn copy(src: &Store, area: &Area, tmp: &Path) -> Result<Copied> {
    let keep: Vec<i64> = src
        .tile_centres()?
        .into_iter()
        .filter(|&(_, lat, lon)| area.contains(lat, lon))
        .map(|(id, _, _)| id)
        .collect();
    if keep.is_empty() {
        return Err(nothing_inside(&src.path));
    }
    copy_tiles(src, &keep, tmp)
}

fn nothing_inside(db: &Path) -> Error {
    Error::NotFound(format!(
        "no tile of {} has its centre inside the area",
        db.display()
    ))
}

/// Assembles the part of a catalog's region inside `area` into a new gallery at `tmp`: from
/// each shard whose extent meets the area, the tiles inside it in the cells the shard owns
/// (a cell of the overlaps counted once). The result holds the same tiles, bytes and
/// vectors as the same export of the unsharded gallery, under ids of its own; refinement
/// features come along only when one shard holds the whole area.
pub fn from_catalog(catalog: &Path, area: &Area, tmp: &Path) -> Result<Copied> {
    from_catalog_where(
        catalog,
        |s| area.intersects(&s.bbox),
        |_, t| area.contains(t.lat, t.lon),
        tmp,
    )
}

/// [`from_catalog`] of the tiles `keep` selects (among the cells each shard owns) from the
/// shards `meets` selects.
pub fn from_catalog_where(
    catalog: &Path,
    meets: impl Fn(&CatalogShard) -> bool,
    keep: impl Fn(&CatalogShard, &TileCell) -> bool,
    tmp: &Path,
) -> Result<Copied> {
    let cat = Catalog::load(catalog)?;
    let mut total: Option<Copied> = None;
    let mut parts = 0;
    for s in cat.shards.iter().filter(|s| meets(s)) {
        let store = cat.open(s)?;
        let kept: Vec<i64> = store
            .tile_cells()?
            .into_iter()
            .filter(|t| s.owns(t.row, t.col) && keep(s, t))
            .map(|t| t.id)
            .collect();
        if kept.is_empty() {
            continue;
        }
        parts += 1;
        total = Some(match total {
            None => copy_tiles(&store, &kept, tmp)?,
            Some(t) => {
                let m = merge_tiles(tmp, &store, &kept)?;
                Copied {
                    tiles: t.tiles + m.tiles,
                    embeddings: m.embeddings,
                    feature_blocks: 0,
                }
            }
        });
    }
    let total = total.ok_or_else(|| nothing_inside(catalog))?;
    Store::open_write(tmp)?.finish_assembly(parts > 1)?;
    Ok(total)
}
