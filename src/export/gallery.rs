//! The onboard flight gallery: a skyfix database holding only the tiles whose centres lie in
//! the area (every epoch and scale) and their embeddings, with the tile ids, parameters and
//! models of the region gallery, so `locate`/`track` give the same answers inside it.

use std::path::Path;

use super::area::Area;
use crate::error::{Error, Result};
use crate::store::copy::{copy_tiles, Copied};
use crate::store::Store;

/// Copies the part of `src` inside `area` into a new gallery at `tmp`.
pub fn copy(src: &Store, area: &Area, tmp: &Path) -> Result<Copied> {
    let keep: Vec<i64> = src
        .tile_centres()?
        .into_iter()
        .filter(|&(_, lat, lon)| area.contains(lat, lon))
        .map(|(id, _, _)| id)
        .collect();
    if keep.is_empty() {
        return Err(Error::NotFound(format!(
            "no tile of {} has its centre inside the area",
            src.path.display()
        )));
    }
    copy_tiles(src, &keep, tmp)
}
