//! The gallery database, and the only module that speaks SQL.
//!
//! A gallery is one SQLite file (WAL) whose schema comes from `migrations/`, applied in order
//! and counted by `PRAGMA user_version`; `PRAGMA application_id` marks it as skyfix's. The
//! submodules are split by what they own:
//!
//! - [`params`]: the gallery's fixed parameters (zoom, grid, tile sizes) and their validation;
//! - [`epochs`]: epochs, their mosaics, the accuracy of their georeferencing, and the
//!   summary `skyfix info` prints;
//! - [`tiles`]: tile listings, images and the metadata queries need;
//! - [`embeddings`]: models, the vector blob codec, embedding writes and the vector loader;
//! - [`spatial`]: nearest-coordinate lookups through the R*Tree;
//! - [`writer`]: the one gallery writer (`build` and `import` share it);
//! - [`features`]: refinement features, each epoch's grid and blocks;
//! - [`shard`]: which shard of which plan a gallery is, and whether its build is complete;
//! - [`copy`]: a region of a gallery copied into a new one (onboard galleries);
//! - [`containers`]: the MBTiles and GeoPackage files `export` writes.
//!
//! The connection is private: other modules ask for what they need through typed methods.

pub(crate) mod containers;
pub(crate) mod copy;
pub mod embeddings;
pub(crate) mod epochs;
pub(crate) mod features;
pub(crate) mod params;
pub mod shard;
pub(crate) mod spatial;
pub(crate) mod tiles;
pub mod writer;

use std::path::{Path, PathBuf};

use rusqlite::{Connection, OpenFlags};

use crate::error::{Error, Result};

pub use crate::imagery::TileFormat;
pub use copy::Copied;
pub use embeddings::ModelRow;
pub use epochs::{
    EpochFeatureSummary, EpochSummary, MapAccuracy, MosaicRow, ScaleCount, ShardInfo, Summary,
    CE95_PER_SIGMA, DEFAULT_MAP_ACCURACY_M, MAX_MAP_ACCURACY_M,
};
pub use features::{FeatureCounts, FeatureGrid};
pub use params::GalleryParams;
pub use shard::ShardStamp;
pub use spatial::NearTile;
pub use tiles::{ScaleWidth, TileCell, TileFilter, TileRow};

/// `PRAGMA application_id` of a skyfix gallery ("SKYF").
pub const APPLICATION_ID: i32 = 0x534B_5946;

/// Schema migrations, applied in order; `PRAGMA user_version` records how many ran.
pub const MIGRATIONS: &[(&str, &str)] = &[
    (
        "0001_gallery",
        include_str!("../../migrations/0001_gallery.sql"),
    ),
    (
        "0002_embeddings",
        include_str!("../../migrations/0002_embeddings.sql"),
    ),
    (
        "0003_classes",
        include_str!("../../migrations/0003_classes.sql"),
    ),
    (
        "0004_adapted_models",
        include_str!("../../migrations/0004_adapted_models.sql"),
    ),
    (
        "0005_epoch_skip_rules",
        include_str!("../../migrations/0005_epoch_skip_rules.sql"),
    ),
    (
        "0006_embeddings_rowid",
        include_str!("../../migrations/0006_embeddings_rowid.sql"),
    ),
    (
        "0007_refine_features",
        include_str!("../../migrations/0007_refine_features.sql"),
    ),
    (
        "0008_map_accuracy",
        include_str!("../../migrations/0008_map_accuracy.sql"),
    ),
];

/// Latest schema version this build knows.
pub fn schema_version() -> i32 {
    MIGRATIONS.len() as i32
}

/// An open gallery.
pub struct Store {
    conn: Connection,
    pub path: PathBuf,
}

fn not_skyfix(path: &Path, why: impl ToString) -> Error {
    Error::NotSkyfixDb {
        path: path.to_path_buf(),
        why: why.to_string(),
        kind: crate::error::ErrorKind::Unsupported,
    }
}

/// What an existing file at a DB path is.
enum Probe {
    /// No file, or an empty one: a new gallery may be created there.
    New,
    /// A skyfix gallery at schema `version`.
    Skyfix(i32),
}

fn probe(path: &Path) -> Result<Probe> {
    match std::fs::metadata(path) {
        Err(_) => return Ok(Probe::New),
        Ok(m) if m.is_dir() => return Err(not_skyfix(path, "is a directory")),
        Ok(m) if !m.is_file() => {
            let kind = crate::input::special_file(path).unwrap_or("not a regular file");
            return Err(not_skyfix(path, format!("is {kind}, not a database file")));
        }
        Ok(m) if m.len() == 0 => return Ok(Probe::New),
        Ok(_) => {}
    }
    let conn = open_ro(path)?;
    let app: i32 = conn
        .query_row("PRAGMA application_id", [], |r| r.get(0))
        .map_err(|e| match e.sqlite_error_code() {
            Some(rusqlite::ErrorCode::NotADatabase) if crate::catalog::is_catalog(path) => {
                not_skyfix(
                    path,
                    "is a catalog of shards, which this command does not read (give it one shard's gallery, or use info, near, search --image, locate, track, serve, eval, or export --format gallery to cut one gallery out of it)",
                )
            }
            Some(rusqlite::ErrorCode::NotADatabase) => {
                not_skyfix(path, "is not an SQLite database")
            }
            _ => not_skyfix(path, format!("cannot be read ({e})")),
        })?;
    if app != APPLICATION_ID {
        return Err(not_skyfix(path, "is not a skyfix database"));
    }
    let version: i32 = conn.query_row("PRAGMA user_version", [], |r| r.get(0))?;
    if version > schema_version() {
        return Err(not_skyfix(
            path,
            format!(
                "has schema version {version}, newer than this skyfix ({}); upgrade skyfix",
                schema_version()
            ),
        ));
    }
    Ok(Probe::Skyfix(version))
}

/// Opens `path` read-only. On storage SQLite cannot write (a read-only mount, a write-protected
/// medium) it cannot create the shared-memory file (`-shm`) a WAL database is read through;
/// such a gallery is opened `immutable` (nothing can change it there), unless its write-ahead
/// log holds changes the database file does not have yet, which is said instead.
fn open_ro(path: &Path) -> Result<Connection> {
    let flags = OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX;
    let conn = Connection::open_with_flags(path, flags)
        .map_err(|e| not_skyfix(path, format!("cannot be opened ({e})")))?;
    match conn.query_row("PRAGMA schema_version", [], |r| r.get::<_, i64>(0)) {
        Err(e) if storage_is_read_only(&e) => {}
        // Other errors (not a database...) are the caller's to name.
        _ => return Ok(conn),
    }
    drop(conn);
    if wal_holds_data(path) {
        return Err(Error::gallery(
            path,
            "is on read-only storage and its write-ahead log (-wal) holds changes not yet in the database file: open it once where it can be written (or copy the three files) to fold them in",
        ));
    }
    let uri = format!("file:{}?immutable=1", uri_path(&std::path::absolute(path)?));
    Connection::open_with_flags(uri, flags | OpenFlags::SQLITE_OPEN_URI)
        .map_err(|e| not_skyfix(path, format!("cannot be opened read-only ({e})")))
}

/// SQLite's answer when it cannot create a WAL database's `-shm` file.
fn storage_is_read_only(e: &rusqlite::Error) -> bool {
    matches!(
        e.sqlite_error_code(),
        Some(rusqlite::ErrorCode::CannotOpen | rusqlite::ErrorCode::ReadOnly)
    )
}

fn wal_holds_data(db: &Path) -> bool {
    let mut wal = db.as_os_str().to_owned();
    wal.push("-wal");
    std::fs::metadata(PathBuf::from(wal)).is_ok_and(|m| m.len() > 0)
}

/// A path as the path part of an SQLite URI: `%`-escapes all but unreserved characters.
fn uri_path(p: &Path) -> String {
    use std::os::unix::ffi::OsStrExt;
    let mut out = String::new();
    for &b in p.as_os_str().as_bytes() {
        if b.is_ascii_alphanumeric() || b"/-._~".contains(&b) {
            out.push(b as char);
        } else {
            out.push_str(&format!("%{b:02X}"));
        }
    }
    out
}

/// Removes a gallery file and its journal files (a new gallery whose creation failed).
pub fn remove_files(db: &Path) {
    for suffix in ["", "-wal", "-shm", "-journal"] {
        let mut p = db.as_os_str().to_owned();
        p.push(suffix);
        let _ = std::fs::remove_file(PathBuf::from(p));
    }
}

impl Store {
    /// Checks `path` without changing it: Ok(true) for an existing gallery, Ok(false) when a
    /// new one may be created there, Err when the file is something else.
    pub fn check(path: &Path) -> Result<bool> {
        Ok(matches!(probe(path)?, Probe::Skyfix(_)))
    }

    /// Opens an existing gallery for reading.
    /// Another read-only connection to this gallery (for a reader that keeps its own
    /// statements, such as a cache on another thread).
    pub fn reopen_read(&self) -> Result<Store> {
        Store::open_read(&self.path)
    }

    pub fn open_read(path: &Path) -> Result<Store> {
        match probe(path)? {
            Probe::New => Err(not_skyfix(
                path,
                "no such gallery (build one with skyfix build)",
            )),
            Probe::Skyfix(v) if v < schema_version() => {
                // An older schema: open writable once to migrate it.
                Store::open_write(path).map_err(|e| match e {
                    Error::Sqlite(s) if storage_is_read_only(&s) => Error::gallery(
                        path,
                        format!("has schema version {v}, which skyfix upgrades once where the file can be written; it is on read-only storage"),
                    ),
                    e => e,
                })
            }
            Probe::Skyfix(_) => {
                let conn = open_ro(path)?;
                conn.busy_timeout(std::time::Duration::from_secs(10))?;
                Ok(Store {
                    conn,
                    path: path.to_path_buf(),
                })
            }
        }
    }

    /// Opens (creating when absent) a gallery for writing, applying pending migrations.
    pub fn open_write(path: &Path) -> Result<Store> {
        probe(path)?;
        let mut conn = Connection::open(path)?;
        conn.busy_timeout(std::time::Duration::from_secs(30))?;
        // Every write transaction takes the write lock when it begins: a deferred one that
        // reads first and writes later meets a concurrent writer's commit with SQLITE_BUSY at
        // once (its snapshot is stale, so the busy timeout cannot help), which is how two
        // builds of one gallery failed with "database is locked".
        conn.set_transaction_behavior(rusqlite::TransactionBehavior::Immediate);
        conn.pragma_update(None, "journal_mode", "WAL")?;
        conn.pragma_update(None, "synchronous", "NORMAL")?;
        conn.pragma_update(None, "foreign_keys", "ON")?;
        let version: i32 = conn.query_row("PRAGMA user_version", [], |r| r.get(0))?;
        if (version as usize) < MIGRATIONS.len() {
            // Immediate: a concurrent writer migrating too waits, then finds nothing to do.
            let tx = conn.transaction_with_behavior(rusqlite::TransactionBehavior::Immediate)?;
            let version: i32 = tx.query_row("PRAGMA user_version", [], |r| r.get(0))?;
            for (_, sql) in &MIGRATIONS[version as usize..] {
                tx.execute_batch(sql)?;
            }
            tx.pragma_update(None, "application_id", APPLICATION_ID)?;
            tx.pragma_update(None, "user_version", schema_version())?;
            tx.commit()?;
        }
        Ok(Store {
            conn,
            path: path.to_path_buf(),
        })
    }

    /// The schema version of the open file.
    pub fn file_schema_version(&self) -> Result<i32> {
        Ok(self
            .conn
            .query_row("PRAGMA user_version", [], |r| r.get(0))?)
    }

    /// Folds the write-ahead log into the database file (at the end of a long write).
    pub fn checkpoint(&self) {
        self.conn
            .pragma_update(None, "wal_checkpoint", "TRUNCATE")
            .ok();
    }

    /// Turns a finished copy into one self-contained file (rollback journal, vacuumed).
    pub fn compact(&self) -> Result<()> {
        self.conn.pragma_update(None, "journal_mode", "DELETE")?;
        self.conn.execute_batch("VACUUM")?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A gallery written by an older skyfix (schema 2, before tile classes) is migrated when
    /// opened for reading, and everything in it reads back.
    #[test]
    fn an_old_schema_gallery_is_migrated_on_open() {
        let dir = tempfile::tempdir().unwrap();
        let db = dir.path().join("old.sqlite");
        {
            let c = Connection::open(&db).unwrap();
            c.execute_batch(include_str!("../../fixtures/gallery_v2.sql"))
                .unwrap();
            let v: i32 = c
                .query_row("PRAGMA user_version", [], |r| r.get(0))
                .unwrap();
            assert_eq!(v, 2);
        }
        let s = Store::open_read(&db).unwrap();
        assert_eq!(s.file_schema_version().unwrap(), schema_version());
        let summary = s.summary().unwrap();
        assert_eq!(summary.tiles, 2);
        assert_eq!(summary.epochs[0].epoch, "2016");
        assert_eq!(summary.epochs[0].map_accuracy_m, None, "not stated");
        assert_eq!(
            s.map_accuracy().unwrap()["2016"],
            MapAccuracy::from_column(None)
        );
        let p = summary.params.unwrap();
        assert_eq!((p.zoom, p.format), (20, TileFormat::Png));
        assert!(
            s.tile_classes().unwrap().is_empty(),
            "old tiles have no class"
        );
        let m = s.query_model(None).unwrap();
        assert_eq!((m.id.as_str(), m.dim, m.embedded), ("toy-4d", 4, 2));
        assert_eq!(
            s.vector("toy-4d", 2).unwrap(),
            Some(vec![1.0, 0.0, 0.0, 0.0])
        );
        let (png, format) = s.tile_image(1).unwrap();
        assert_eq!(format, "png");
        assert_eq!(image::load_from_memory(&png).unwrap().width(), 2);
        assert_eq!(s.near(46.76, -92.12, 5.0, None).unwrap()[0].id, 1);
        // Opened again, it is current: read-only from now on.
        drop(s);
        let again = Store::open_read(&db).unwrap();
        assert_eq!(again.file_schema_version().unwrap(), schema_version());
    }

    /// 384-d f32 vectors take about their own size in the file (schema 6): in the old
    /// WITHOUT ROWID table each spilled to an overflow page and took 4.7 KB.
    #[test]
    fn vectors_are_stored_without_overflow_pages() {
        let dir = tempfile::tempdir().unwrap();
        let db = dir.path().join("g.sqlite");
        let s = Store::open_write(&db).unwrap();
        s.conn.pragma_update(None, "foreign_keys", "OFF").unwrap();
        let pages = |s: &Store| -> i64 {
            s.conn
                .query_row("PRAGMA page_count", [], |r| r.get(0))
                .unwrap()
        };
        let before = pages(&s);
        let v = crate::store::embeddings::to_blob(&[0.05f32; 384]);
        for id in 1..=500i64 {
            s.conn
                .execute(
                    "INSERT INTO embeddings (tile_id, model_id, vector) VALUES (?1, 'm', ?2)",
                    rusqlite::params![id, v],
                )
                .unwrap();
        }
        let page: i64 = s
            .conn
            .query_row("PRAGMA page_size", [], |r| r.get(0))
            .unwrap();
        let per_vector = (pages(&s) - before) * page / 500;
        assert!(per_vector < 2200, "{per_vector} bytes per 1536-byte vector");
    }

    /// A stored value no skyfix writes is an error naming the gallery, not a crash.
    #[test]
    fn corrupt_stored_values_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let db = dir.path().join("bad.sqlite");
        {
            let c = Connection::open(&db).unwrap();
            c.execute_batch(include_str!("../../fixtures/gallery_v2.sql"))
                .unwrap();
            c.execute_batch("UPDATE models SET dim = 999999999")
                .unwrap();
        }
        let s = Store::open_read(&db).unwrap();
        let e = s.query_model(None).unwrap_err().to_string();
        assert!(
            e.contains("bad.sqlite") && e.contains("dim 999999999"),
            "{e}"
        );
        drop(s);
        let c = Connection::open(&db).unwrap();
        c.execute_batch("UPDATE gallery SET value = '-3' WHERE key = 'out_px'")
            .unwrap();
        let e = Store::open_read(&db)
            .unwrap()
            .params()
            .unwrap_err()
            .to_string();
        assert!(e.contains("corrupt gallery parameter"), "{e}");
        c.execute_batch(
            "UPDATE gallery SET value = '256' WHERE key = 'out_px';
             UPDATE epochs SET map_accuracy_m = -1",
        )
        .unwrap();
        let s = Store::open_read(&db).unwrap();
        for e in [
            s.summary().unwrap_err().to_string(),
            s.map_accuracy().unwrap_err().to_string(),
        ] {
            assert!(
                e.contains("bad.sqlite") && e.contains("corrupt map accuracy of epoch 2016"),
                "{e}"
            );
        }
    }
}
