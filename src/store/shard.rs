//! A gallery built as one shard of a plan (`build --plan --shard`): which plan and shard it
//! is, and whether its build walked every cell. Both live in the `gallery` table, written in
//! the transaction that creates the gallery (the stamp) and after the last commit of a
//! complete walk (the mark), so a catalog can refuse a shard from another plan or one still
//! being built.

use rusqlite::types::ValueRef;
use rusqlite::Connection;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::params::{get_value, set_value};
use super::Store;
use crate::error::{Error, Result};
use crate::grid::CellWindow;

const PLAN_KEY: &str = "plan_id";
const SHARD_KEY: &str = "plan_shard";
const COMPLETE_KEY: &str = "plan_shard_complete";
const CORE_KEY: &str = "plan_shard_core";
const COUNT_KEY: &str = "plan_shards";

/// Which shard of which plan a gallery is.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardStamp {
    /// The plan's id (sha256 of its content).
    pub plan_id: String,
    /// The shard's index in the plan, from 0.
    pub shard: usize,
    /// The cells it owns (a catalog counts a cell only in the shard that owns it).
    pub core: CellWindow,
    /// How many shards the plan has.
    pub shards: usize,
}

impl ShardStamp {
    fn describe(&self) -> String {
        format!("shard {} of plan {}", self.shard, short(&self.plan_id))
    }
}

/// The first 12 characters of an id, as messages show it.
pub fn short(id: &str) -> &str {
    &id[..id.len().min(12)]
}

/// The stamp in `conn`'s gallery, if any.
pub(super) fn read_stamp(conn: &Connection, db: &std::path::Path) -> Result<Option<ShardStamp>> {
    let (Some(plan_id), Some(shard)) = (get_value(conn, PLAN_KEY)?, get_value(conn, SHARD_KEY)?)
    else {
        return Ok(None);
    };
    let corrupt = |key: &str, v: &str| Error::corrupt(db, format!("corrupt {key} '{v}'"));
    let core = get_value(conn, CORE_KEY)?.unwrap_or_default();
    let count = get_value(conn, COUNT_KEY)?.unwrap_or_default();
    Ok(Some(ShardStamp {
        plan_id,
        shard: shard.parse().map_err(|_| corrupt(SHARD_KEY, &shard))?,
        core: serde_json::from_str(&core).map_err(|_| corrupt(CORE_KEY, &core))?,
        shards: count.parse().map_err(|_| corrupt(COUNT_KEY, &count))?,
    }))
}

/// Stamps a new gallery (inside the caller's transaction).
pub(super) fn write_stamp(conn: &Connection, s: &ShardStamp) -> Result<()> {
    set_value(conn, PLAN_KEY, &s.plan_id)?;
    set_value(conn, SHARD_KEY, &s.shard.to_string())?;
    let core = serde_json::to_string(&s.core).expect("a window serialises");
    set_value(conn, CORE_KEY, &core)?;
    set_value(conn, COUNT_KEY, &s.shards.to_string())
}

/// Removes a stamp (a gallery assembled from several shards is none of them).
pub(super) fn clear_stamp(conn: &Connection) -> Result<()> {
    for key in [PLAN_KEY, SHARD_KEY, CORE_KEY, COUNT_KEY, COMPLETE_KEY] {
        conn.execute("DELETE FROM gallery WHERE key = ?1", [key])?;
    }
    Ok(())
}

/// Refuses to build into an existing gallery that is not the same shard of the same plan as
/// this build (either way: a shard build into a plain gallery, a plain build into a shard).
pub(super) fn check_stamp(
    conn: &Connection,
    db: &std::path::Path,
    want: Option<&ShardStamp>,
) -> Result<()> {
    let have = read_stamp(conn, db)?;
    if have.as_ref() == want {
        return Ok(());
    }
    let why = match (have, want) {
        (Some(h), Some(w)) => format!(
            "is {}; this build is {} (use a new --db)",
            h.describe(),
            w.describe()
        ),
        (Some(h), None) => format!(
            "is {}; build it with --plan and --shard {}",
            h.describe(),
            h.shard
        ),
        (None, Some(w)) => format!(
            "was not built from a plan; {} needs a new --db",
            w.describe()
        ),
        (None, None) => unreachable!("equal stamps return early"),
    };
    Err(Error::gallery(db, why))
}

impl Store {
    /// The plan and shard this gallery was built as, if any.
    pub fn shard_stamp(&self) -> Result<Option<ShardStamp>> {
        read_stamp(&self.conn, &self.path)
    }

    /// Refuses a build whose shard (or lack of one) is not this gallery's.
    pub fn check_stamp(&self, want: Option<&ShardStamp>) -> Result<()> {
        check_stamp(&self.conn, &self.path, want)
    }

    /// Whether a build of this shard walked all of its cells.
    pub fn shard_complete(&self) -> Result<bool> {
        Ok(get_value(&self.conn, COMPLETE_KEY)?.as_deref() == Some("1"))
    }

    /// Marks the shard's build complete (after its last commit).
    pub fn mark_shard_complete(&mut self) -> Result<()> {
        let tx = self.conn.transaction()?;
        set_value(&tx, COMPLETE_KEY, "1")?;
        tx.commit()?;
        Ok(())
    }

    /// Tiles whose cell lies in `w` (every epoch and scale).
    pub fn count_in_window(&self, w: CellWindow) -> Result<u64> {
        let n: i64 = self.conn.query_row(
            "SELECT count(*) FROM tiles WHERE row >= ?1 AND row < ?2 AND col >= ?3 AND col < ?4",
            rusqlite::params![w.rows[0], w.rows[1], w.cols[0], w.cols[1]],
            |r| r.get(0),
        )?;
        Ok(n as u64)
    }

    /// A digest of what the gallery holds, the same for two builds of the same content
    /// whatever their order or time: sha256 over its parameters, its models (id, dim,
    /// file sha256) and its tiles in grid order (epoch label, scale, row, column, centre,
    /// image, and each vector by model).
    pub fn content_digest(&self) -> Result<String> {
        let mut h = Sha256::new();
        let params = serde_json::to_vec(&self.params()?).expect("parameters serialise");
        blob(&mut h, &params);
        let mut st = self
            .conn
            .prepare("SELECT id, dim, file_sha256 FROM models ORDER BY id")?;
        let mut rows = st.query([])?;
        while let Some(r) = rows.next()? {
            blob(&mut h, r.get::<_, String>(0)?.as_bytes());
            h.update(r.get::<_, i64>(1)?.to_le_bytes());
            blob(&mut h, r.get::<_, String>(2)?.as_bytes());
        }
        let mut st = self.conn.prepare(
            "SELECT e.label, t.scale, t.row, t.col, t.lat, t.lon, t.image, m.model_id, m.vector
             FROM tiles t JOIN epochs e ON e.id = t.epoch_id
             LEFT JOIN embeddings m ON m.tile_id = t.id
             ORDER BY e.label, t.scale, t.row, t.col, m.model_id",
        )?;
        let mut rows = st.query([])?;
        while let Some(r) = rows.next()? {
            blob(&mut h, r.get::<_, String>(0)?.as_bytes());
            for i in [1, 4, 5] {
                h.update(r.get::<_, f64>(i)?.to_le_bytes());
            }
            for i in [2, 3] {
                h.update(r.get::<_, i64>(i)?.to_le_bytes());
            }
            for i in [6, 7, 8] {
                match r.get_ref(i)? {
                    ValueRef::Text(b) | ValueRef::Blob(b) => {
                        h.update([1u8]);
                        blob(&mut h, b)
                    }
                    _ => h.update([0u8]),
                }
            }
        }
        Ok(format!("{:x}", h.finalize()))
    }
}

/// A length-prefixed byte string into a hash, so field boundaries are unambiguous.
fn blob(h: &mut Sha256, b: &[u8]) {
    h.update((b.len() as u64).to_le_bytes());
    h.update(b);
}
