//! A model's identity is everything that changes its vectors: the ONNX file (sha256), the
//! input it is fed, the pre-processing (input size, channel order, mean, std), the output
//! tensor, the pooling, token normalisation and mask, the patch tensor, the fitted
//! transform (`skyfix adapt`), the dimension, and the precision and execution provider the
//! graph runs with (the same file gives other vectors at bf16, or on OpenVINO). One id in a gallery is one vector space, so a
//! manifest under a stored id must agree on all of it; a difference is refused naming the
//! field. A manifest is also tried on one real forward pass before anything is written, so
//! a pooling, dim or output that does not fit the model (or a non-finite output) fails
//! with the gallery untouched.

use std::path::Path;

use image::RgbImage;

use super::{Embedder, Manifest};
use crate::error::{Error, Result};
use crate::store::{ModelRow, Store};

/// The fields that make a model's vectors, beside the file, in the order they are compared.
fn fields(m: &Manifest, input: &str) -> [(&'static str, String); 14] {
    [
        ("dim", m.dim.to_string()),
        ("pooling", format!("{:?}", m.pooling).to_lowercase()),
        ("output", m.output.clone()),
        ("input_size", m.input_size.to_string()),
        ("mean", format!("{:?}", m.mean)),
        ("std", format!("{:?}", m.std)),
        (
            "channel_order",
            format!("{:?}", m.channel_order).to_lowercase(),
        ),
        ("input", input.to_string()),
        ("token_norm", m.token_norm.to_string()),
        ("circle", m.circle.to_string()),
        ("patch_output", m.patch_output.clone().unwrap_or_default()),
        ("transform", m.transform.clone().unwrap_or_default()),
        (
            "precision",
            m.precision.map(|p| p.name()).unwrap_or_default().into(),
        ),
        ("provider", m.runs_on().name().into()),
    ]
}

/// The first identity field where the loaded model `e` differs from the gallery's record
/// `row` of the same id: (field, the gallery's value, the new value).
pub fn difference(store: &Store, row: &ModelRow, e: &Embedder) -> Result<Option<[String; 3]>> {
    if row.file_sha256 != e.file_sha256 {
        return Ok(Some([
            "file sha256".into(),
            row.file_sha256[..12].to_string(),
            e.file_sha256[..12].to_string(),
        ]));
    }
    let stored = Manifest::parse(&row.manifest, Path::new("/"), &store.path)?;
    // Same file: a stored manifest without an input name meant the first input.
    let stored_input = stored.input.as_deref().unwrap_or(e.first_input());
    let diff = fields(&stored, stored_input)
        .into_iter()
        .zip(fields(&e.manifest, e.input_name()))
        .find(|(a, b)| a.1 != b.1)
        .map(|((name, have), (_, want))| [name.to_string(), have, want]);
    Ok(diff)
}

/// Refuses to add vectors of `e` to a gallery whose model of the same id differs from it.
pub fn check_same(store: &Store, e: &Embedder) -> Result<()> {
    let Some(row) = store.model(&e.manifest.id)? else {
        return Ok(());
    };
    match difference(store, &row, e)? {
        None => Ok(()),
        Some([field, have, want]) => Err(Error::gallery(
            &store.path,
            format!(
                "holds embeddings of model '{}' made with {field} {have}, but {} has {field} {want}: give the new model another id",
                row.id,
                e.manifest.model.display()
            ),
        )),
    }
}

/// One forward pass of `e` on `img`: the output's shape must fit the pooling and dim, and
/// every value must be finite (see [`super::pool`]).
pub fn probe(e: &mut Embedder, img: &RgbImage) -> Result<()> {
    e.embed_images(&[img]).map(|_| ())
}

/// An image to probe a model with before any tile exists: a colour gradient with a checker
/// pattern (a model fed it yields finite features, as on any real image).
pub fn probe_image() -> RgbImage {
    RgbImage::from_fn(64, 64, |x, y| {
        let c = if (x / 8 + y / 8) % 2 == 0 { 40 } else { 0 };
        image::Rgb([(x * 3 + c) as u8, (y * 3 + c) as u8, ((x + y) * 2) as u8])
    })
}

/// What `embed` checks read-only before it writes anything: the gallery has tiles, a model
/// of the same id is the same model, and one real forward pass on the first tile still to
/// embed works. Returns the ids of the tiles still to embed.
pub fn check_gallery(db: &Path, e: &mut Embedder) -> Result<Vec<i64>> {
    let store = Store::open_read(db)?;
    if store.tile_count()? == 0 {
        return Err(Error::gallery(db, "has no tiles to embed"));
    }
    check_same(&store, e)?;
    let todo = store.unembedded_tiles(&e.manifest.id)?;
    if let Some(&id) = todo.first() {
        let (bytes, _) = store.tile_image(id)?;
        let img = crate::imagery::decode(&bytes)
            .map_err(|why| Error::corrupt(db, format!("tile {id} image is corrupt: {why}")))?;
        probe(e, &img.to_rgb8())?;
    }
    Ok(todo)
}

/// The checks of a build or import that embeds afterwards, made before any tile is cut:
/// a forward pass on [`probe_image`], and the identity against an existing gallery's model.
pub fn check_before_build(db: &Path, e: &mut Embedder) -> Result<()> {
    probe(e, &probe_image())?;
    if Store::check(db)? {
        check_same(&Store::open_read(db)?, e)?;
    }
    Ok(())
}
