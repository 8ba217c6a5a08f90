//! A gallery built as one shard of a plan (`build --plan --shard`): which plan and shard it
//! is, and whether its build walked every cell. Both live in the `gallery` table, written in
//! the transaction that creates the gallery (the stamp) and after the last commit of a
//! complete walk (the mark), so a catalog can refuse a shard from another plan or one still
//! being built.

use rusqlite::Connection;
use serde::{Deserialize, Serialize};

use super::params::{get_value, set_value};
use super::Store;
use crate::error::{Error, Result};

const PLAN_KEY: &str = "plan_id";
const SHARD_KEY: &str = "plan_shard";
const COMPLETE_KEY: &str = "plan_shard_complete";

/// Which shard of which plan a gallery is.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardStamp {
    /// The plan's id (sha256 of its content).
    pub plan_id: String,
    /// The shard's index in the plan, from 0.
    pub shard: usize,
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
    let shard = shard
        .parse()
        .map_err(|_| Error::corrupt(db, format!("corrupt {SHARD_KEY} '{shard}'")))?;
    Ok(Some(ShardStamp { plan_id, shard }))
}

/// Stamps a new gallery (inside the caller's transaction).
pub(super) fn write_stamp(conn: &Connection, s: &ShardStamp) -> Result<()> {
    set_value(conn, PLAN_KEY, &s.plan_id)?;
    set_value(conn, SHARD_KEY, &s.shard.to_string())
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
}
