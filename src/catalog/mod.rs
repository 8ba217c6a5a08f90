//! A catalog: the shards of one plan (`build --plan --shard`) read as one gallery.
//!
//! `skyfix catalog -o region.catalog shards/*.sqlite` checks that the shards are of one
//! plan, share the grid parameters and the model identity, were built to the end and are
//! embedded, and records each shard's extent, epochs, counts, file sha256 and content
//! digest. A shard owns the cells of its core; the cells of its margin are owned by a
//! neighbour and hold the same bytes and vectors there, so a read through the catalog
//! counts a cell only in the shard that owns it (see [`route`]).

pub mod assemble;
pub mod route;
pub mod search;

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::error::{Error, Result};
use crate::geo::BBox;
use crate::grid::CellWindow;
use crate::store::shard::short;
use crate::store::{GalleryParams, Store, Summary};

/// `format` of a catalog file.
pub const CATALOG_FORMAT: &str = "skyfix-catalog";
/// The catalog layout this skyfix reads and writes.
pub const CATALOG_VERSION: u32 = 1;

/// A model every shard is embedded with.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CatalogModel {
    pub id: String,
    pub dim: usize,
    pub file_sha256: String,
    /// An adapted model's fitted transform (sha256): shards adapted each on its own hold
    /// different models under one id, and are refused.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub transform_sha256: Option<String>,
}

/// One shard of the catalog.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CatalogShard {
    /// Its index in the plan.
    pub index: usize,
    /// The gallery file: relative to the catalog's folder when it lies under it.
    pub path: String,
    /// The cells it owns.
    pub core: CellWindow,
    /// A box holding its tiles' centres, margin included.
    pub bbox: BBox,
    pub epochs: Vec<String>,
    /// Tiles stored, margin included.
    pub tiles: u64,
    /// Tiles of the cells it owns: the ones a read through the catalog uses.
    pub owned_tiles: u64,
    /// sha256 of the file.
    pub sha256: String,
    /// sha256 of its content ([`Store::content_digest`]): the same for two builds of the
    /// shard, where the files differ (build times).
    pub digest: String,
}

/// A catalog file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Catalog {
    pub format: String,
    pub version: u32,
    pub plan_id: String,
    /// Shards in the plan (the catalog may hold fewer, with `--partial`).
    pub plan_shards: usize,
    pub params: GalleryParams,
    pub scales: Vec<f64>,
    pub models: Vec<CatalogModel>,
    /// Every shard's epochs.
    pub epochs: Vec<String>,
    /// In the order of their index.
    pub shards: Vec<CatalogShard>,
    /// Distinct tiles: each shard's owned ones.
    pub tiles: u64,
    /// sha256 of the plan id and each shard's (index, digest): two catalogs of the same
    /// shards, however built, have the same digest.
    pub digest: String,
    /// The catalog file's folder, which relative shard paths start from.
    #[serde(skip)]
    pub dir: PathBuf,
}

/// One shard file as read and checked.
struct Read {
    path: PathBuf,
    summary: Summary,
    stamp: crate::store::ShardStamp,
    owned: u64,
    digest: String,
}

/// Reads one shard: a gallery built as a shard of a plan, to the end, every tile embedded
/// by every model it has.
fn read_shard(path: &Path) -> Result<Read> {
    if !path.is_file() {
        return Err(Error::input(path, "no such shard file"));
    }
    let store = Store::open_read(path)?;
    let Some(stamp) = store.shard_stamp()? else {
        return Err(Error::gallery(
            path,
            "was not built as a shard of a plan (skyfix build --plan P --shard K)",
        ));
    };
    if !store.shard_complete()? {
        return Err(Error::gallery(
            path,
            format!(
                "shard {} is still being built (run its build --plan --shard {} to the end)",
                stamp.shard, stamp.shard
            ),
        ));
    }
    let summary = store.summary()?;
    for m in &summary.models {
        if m.embedded < summary.tiles {
            return Err(Error::gallery(
                path,
                format!(
                    "{} of its {} tiles are not embedded with model {} (run skyfix embed on it)",
                    summary.tiles - m.embedded,
                    summary.tiles,
                    m.id
                ),
            ));
        }
    }
    Ok(Read {
        path: path.to_path_buf(),
        owned: store.count_in_window(stamp.core)?,
        digest: store.content_digest()?,
        summary,
        stamp,
    })
}

/// Models of a shard as the catalog records them.
fn models_of(s: &Summary) -> Vec<CatalogModel> {
    let mut m: Vec<CatalogModel> = s
        .models
        .iter()
        .map(|m| CatalogModel {
            id: m.id.clone(),
            dim: m.dim,
            file_sha256: m.file_sha256.clone(),
            transform_sha256: m.transform_sha256.clone(),
        })
        .collect();
    m.sort_by(|a, b| a.id.cmp(&b.id));
    m
}

impl Catalog {
    /// The region's scales and their tile widths, as a gallery of every shard lists them
    /// ([`crate::localize::gallery_scales`]): read from the first shards until each of the
    /// catalog's scales is found (every shard normally holds them all).
    pub fn gallery_scales(&self) -> Result<Vec<crate::localize::query::GalleryScale>> {
        let mut found: Vec<crate::localize::query::GalleryScale> = Vec::new();
        for s in &self.shards {
            if self
                .scales
                .iter()
                .all(|x| found.iter().any(|f| f.scale == *x))
            {
                break;
            }
            for g in crate::localize::gallery_scales(&self.open(s)?, &self.params)? {
                if !found.iter().any(|f| f.scale == g.scale) {
                    found.push(g);
                }
            }
        }
        found.sort_by(|a, b| a.scale.total_cmp(&b.scale));
        Ok(found)
    }
}

/// The first field where two values differ, as `name: a vs b` (None when equal).
fn first_difference<T: Serialize>(a: &T, b: &T) -> Option<String> {
    let (a, b) = (serde_json::to_value(a).ok()?, serde_json::to_value(b).ok()?);
    match (&a, &b) {
        (serde_json::Value::Object(x), serde_json::Value::Object(y)) => {
            x.iter().find(|(k, v)| y.get(*k) != Some(v)).map(|(k, v)| {
                format!(
                    "{k} {v} where the first shard's is {}",
                    y.get(k).unwrap_or(&serde_json::Value::Null)
                )
            })
        }
        _ => (a != b).then(|| format!("{a} where the first shard's is {b}")),
    }
}

/// Refuses a shard that does not match the first: another plan, grid or model.
fn check_against(first: &Read, r: &Read) -> Result<()> {
    let (f, s) = (&first.stamp, &r.stamp);
    if s.plan_id != f.plan_id {
        return Err(Error::gallery(
            &r.path,
            format!(
                "is shard {} of plan {}; {} is of plan {} (shards of two plans do not mix)",
                s.shard,
                short(&s.plan_id),
                first.path.display(),
                short(&f.plan_id)
            ),
        ));
    }
    if let Some(d) = first_difference(&r.summary.params, &first.summary.params) {
        return Err(Error::gallery(&r.path, format!("has grid parameter {d}")));
    }
    if r.summary.scales != first.summary.scales {
        return Err(Error::gallery(
            &r.path,
            format!(
                "has scales {:?} where the first shard's are {:?}",
                r.summary.scales, first.summary.scales
            ),
        ));
    }
    let (a, b) = (models_of(&r.summary), models_of(&first.summary));
    if a != b {
        let d = a
            .iter()
            .zip(&b)
            .find_map(|(x, y)| first_difference(x, y))
            .unwrap_or_else(|| format!("{} models where the first shard has {}", a.len(), b.len()));
        let why = match d.starts_with("transform_sha256") {
            true => {
                " (adapted on its own: adapt the gallery exported for a flight, not each shard)"
            }
            false => "",
        };
        return Err(Error::gallery(&r.path, format!("has model {d}{why}")));
    }
    Ok(())
}

/// What to catalogue.
#[derive(Debug, Clone)]
pub struct CatalogOptions {
    pub shards: Vec<PathBuf>,
    /// The catalog file to be written (relative shard paths are recorded from its folder).
    pub output: PathBuf,
    /// Allow a subset of the plan's shards.
    pub partial: bool,
}

/// The catalog of `o.shards`, checked.
pub fn make(o: &CatalogOptions) -> Result<Catalog> {
    let Some(first_path) = o.shards.first() else {
        return Err(Error::MissingValue {
            what: "shard",
            why: "give the shard galleries to catalogue".into(),
        });
    };
    let mut reads = vec![read_shard(first_path)?];
    for p in &o.shards[1..] {
        let r = read_shard(p)?;
        check_against(&reads[0], &r)?;
        if let Some(d) = reads.iter().find(|d| d.stamp.shard == r.stamp.shard) {
            return Err(Error::gallery(
                p,
                format!("is shard {}, as {} is", r.stamp.shard, d.path.display()),
            ));
        }
        reads.push(r);
    }
    reads.sort_by_key(|r| r.stamp.shard);
    let plan_shards = reads[0].stamp.shards;
    if !o.partial {
        let have: BTreeSet<usize> = reads.iter().map(|r| r.stamp.shard).collect();
        if let Some(k) = (0..plan_shards).find(|k| !have.contains(k)) {
            return Err(Error::invalid(
                "shard",
                k,
                format!(
                    "shard {k} of plan {} ({plan_shards} shards) is not given (give every shard, or --partial)",
                    short(&reads[0].stamp.plan_id)
                ),
            ));
        }
    }
    assemble(reads, o)
}

/// The catalog of checked shards, in index order.
fn assemble(reads: Vec<Read>, o: &CatalogOptions) -> Result<Catalog> {
    let dir = absolute_dir(&o.output);
    let mut shards = Vec::with_capacity(reads.len());
    for r in &reads {
        let sha256 = crate::embed::file_sha256(&r.path).map_err(|e| Error::input(&r.path, e))?;
        let bbox = r.summary.centres_bbox.unwrap_or(BBox {
            min_lat: 0.0,
            min_lon: 0.0,
            max_lat: 0.0,
            max_lon: 0.0,
        });
        shards.push(CatalogShard {
            index: r.stamp.shard,
            path: relative_to(&r.path, &dir),
            core: r.stamp.core,
            bbox,
            epochs: r.summary.epochs.iter().map(|e| e.epoch.clone()).collect(),
            tiles: r.summary.tiles as u64,
            owned_tiles: r.owned,
            sha256,
            digest: r.digest.clone(),
        });
    }
    let first = &reads[0];
    let epochs: BTreeSet<String> = shards.iter().flat_map(|s| s.epochs.clone()).collect();
    let mut c = Catalog {
        format: CATALOG_FORMAT.into(),
        version: CATALOG_VERSION,
        plan_id: first.stamp.plan_id.clone(),
        plan_shards: first.stamp.shards,
        params: first.summary.params.expect("a built shard has parameters"),
        scales: first.summary.scales.clone(),
        models: models_of(&first.summary),
        epochs: epochs.into_iter().collect(),
        tiles: shards.iter().map(|s| s.owned_tiles).sum(),
        shards,
        digest: String::new(),
        dir,
    };
    c.digest = c.content_digest();
    Ok(c)
}

impl Catalog {
    /// sha256 of the plan id and every shard's (index, digest).
    pub fn content_digest(&self) -> String {
        let mut h = Sha256::new();
        h.update(self.plan_id.as_bytes());
        for s in &self.shards {
            h.update((s.index as u64).to_le_bytes());
            h.update(s.digest.as_bytes());
        }
        format!("{:x}", h.finalize())
    }

    /// Reads a catalog file and checks its format, version and digest.
    pub fn load(path: &Path) -> Result<Catalog> {
        let text = crate::input::read_text(path, crate::input::PLAN)?;
        let mut c: Catalog = serde_json::from_str(&text)
            .map_err(|e| Error::input(path, format!("not a skyfix catalog: {e}")))?;
        if c.format != CATALOG_FORMAT || c.version != CATALOG_VERSION {
            return Err(Error::input(
                path,
                format!(
                    "is {} version {}; this skyfix reads {CATALOG_FORMAT} version {CATALOG_VERSION}",
                    c.format, c.version
                ),
            ));
        }
        if c.content_digest() != c.digest {
            return Err(Error::input(
                path,
                "its shards do not match its digest (edited by hand? make it again with skyfix catalog)",
            ));
        }
        c.dir = absolute_dir(path);
        Ok(c)
    }

    /// A box holding every shard's tile centres (None for a catalog without shards).
    pub fn centres_bbox(&self) -> Option<BBox> {
        self.shards
            .iter()
            .map(|s| s.bbox)
            .reduce(|a, b| a.union(&b))
    }

    /// Where shard `s`'s file is.
    pub fn shard_path(&self, s: &CatalogShard) -> PathBuf {
        self.dir.join(&s.path)
    }

    /// Opens shard `s`, checking that the file is still the one catalogued (its content
    /// digest is too slow to check on every open; its stamp and tile count are not).
    pub fn open(&self, s: &CatalogShard) -> Result<Store> {
        let path = self.shard_path(s);
        if !path.is_file() {
            return Err(Error::input(
                &path,
                format!("shard {} of the catalog is missing", s.index),
            ));
        }
        let store = Store::open_read(&path)?;
        let stamp = store.shard_stamp()?;
        let same = stamp
            .as_ref()
            .is_some_and(|st| st.plan_id == self.plan_id && st.shard == s.index);
        if !same || store.tile_count()? as u64 != s.tiles {
            return Err(Error::gallery(
                &path,
                format!(
                    "is no longer shard {} as catalogued (make the catalog again)",
                    s.index
                ),
            ));
        }
        Ok(store)
    }
}

/// Whether `path` is a catalog file (JSON) rather than a gallery (SQLite).
pub fn is_catalog(path: &Path) -> bool {
    // Only a regular file is opened: a FIFO or a device would block or never end, and is
    // left to the gallery's own checks to refuse.
    if !std::fs::metadata(path).is_ok_and(|m| m.is_file()) {
        return false;
    }
    let mut head = [0u8; 64];
    let Ok(n) = std::fs::File::open(path).and_then(|mut f| std::io::Read::read(&mut f, &mut head))
    else {
        return false;
    };
    String::from_utf8_lossy(&head[..n])
        .trim_start()
        .starts_with('{')
}

fn absolute_dir(file: &Path) -> PathBuf {
    let abs = std::path::absolute(file).unwrap_or_else(|_| file.to_path_buf());
    abs.parent().map_or(PathBuf::from("."), Path::to_path_buf)
}

/// `p` relative to `dir` when it lies under it, else absolute.
fn relative_to(p: &Path, dir: &Path) -> String {
    let abs = std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf());
    abs.strip_prefix(dir)
        .map_or(abs.clone(), Path::to_path_buf)
        .display()
        .to_string()
}
