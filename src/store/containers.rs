//! The SQLite tile containers `export` writes: MBTiles 1.3 and GeoPackage tiles. Each is
//! written into the export's temporary path in one transaction; the caller renames it into
//! place when it is finished.

use std::path::Path;

use rusqlite::{params, Connection, OptionalExtension};

use crate::error::{Error, Result};
use crate::geo;

/// Half the Web Mercator world, metres.
fn half_world() -> f64 {
    std::f64::consts::PI * geo::EARTH_RADIUS_M
}

/// A fresh SQLite file for a tile container, all writes in one transaction until finished.
fn container(path: &Path, schema: &str) -> Result<Connection> {
    let conn = Connection::open(path).map_err(|e| Error::Output {
        path: path.to_path_buf(),
        why: format!("cannot create: {e}"),
    })?;
    // A temporary file renamed at the end: no journal needed while it is written.
    conn.pragma_update(None, "journal_mode", "OFF")?;
    conn.pragma_update(None, "synchronous", "OFF")?;
    conn.execute_batch(schema)?;
    conn.execute_batch("BEGIN")?;
    Ok(conn)
}

/// Commits and leaves a plain rollback-journal database (one file, no -wal).
fn close(conn: Connection) -> Result<()> {
    conn.execute_batch("COMMIT")?;
    conn.pragma_update(None, "journal_mode", "DELETE")?;
    conn.close().map_err(|(_, e)| Error::Sqlite(e))
}

/// MBTiles 1.3: TMS rows (`tile_row = 2^z - 1 - y`).
pub struct MbTiles {
    conn: Connection,
}

impl MbTiles {
    pub fn create(path: &Path) -> Result<MbTiles> {
        Ok(MbTiles {
            conn: container(path, include_str!("../../migrations/export/mbtiles.sql"))?,
        })
    }

    /// Writes the metadata rows, `agg_tiles_hash` among them, and closes the file.
    pub fn finish(self, metadata: &[(&str, String)]) -> Result<()> {
        let hash = self.agg_tiles_hash()?;
        let rows = metadata.iter().map(|(k, v)| (*k, v.as_str()));
        for (k, v) in rows.chain([("agg_tiles_hash", hash.as_str())]) {
            self.conn.execute(
                "INSERT INTO metadata (name, value) VALUES (?1, ?2)",
                params![k, v],
            )?;
        }
        close(self.conn)
    }

    /// martin's `agg_tiles_hash`: the MD5 (upper-case hex) of every tile's zoom, column and
    /// row as decimal text followed by its bytes, in (zoom, column, row) order; the MD5 of
    /// nothing when there are no tiles. `mbtiles validate` recomputes it.
    fn agg_tiles_hash(&self) -> Result<String> {
        use md5::{Digest, Md5};
        let mut md5 = Md5::new();
        let mut st = self.conn.prepare(
            "SELECT zoom_level, tile_column, tile_row, tile_data FROM tiles
             ORDER BY zoom_level, tile_column, tile_row",
        )?;
        let mut rows = st.query([])?;
        while let Some(r) = rows.next()? {
            let (z, x, y): (i64, i64, i64) = (r.get(0)?, r.get(1)?, r.get(2)?);
            md5.update(format!("{z}{x}{y}"));
            md5.update(r.get::<_, Vec<u8>>(3)?);
        }
        Ok(md5.finalize().iter().map(|b| format!("{b:02X}")).collect())
    }
}

fn tms_row(z: u8, y: u32) -> u32 {
    (1u32 << z) - 1 - y
}

impl MbTiles {
    /// Stores tile (z, x, y) (XYZ row) as TMS row.
    pub fn put(&mut self, z: u8, x: u32, y: u32, data: &[u8]) -> Result<()> {
        self.conn
            .prepare_cached(
                "INSERT OR REPLACE INTO tiles (zoom_level, tile_column, tile_row, tile_data)
                 VALUES (?1, ?2, ?3, ?4)",
            )?
            .execute(params![z, x, tms_row(z, y), data])?;
        Ok(())
    }

    /// Tile (z, x, y), if stored.
    pub fn get(&mut self, z: u8, x: u32, y: u32) -> Result<Option<Vec<u8>>> {
        Ok(self
            .conn
            .prepare_cached(
                "SELECT tile_data FROM tiles
                 WHERE zoom_level = ?1 AND tile_column = ?2 AND tile_row = ?3",
            )?
            .query_row(params![z, x, tms_row(z, y)], |r| r.get(0))
            .optional()?)
    }
}

/// A GeoPackage tile pyramid in EPSG:3857 on the GoogleMapsCompatible grid (the tile matrix
/// set spans the whole Web Mercator world, so GeoPackage rows are XYZ rows).
pub struct Gpkg {
    conn: Connection,
    table: String,
}

/// A GeoPackage table name from a file stem: letters, digits and `_`, not starting with a
/// digit or `gpkg_`.
pub fn table_name(stem: &str) -> String {
    let mut s: String = stem
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
        .collect();
    if s.is_empty() || s.starts_with(|c: char| c.is_ascii_digit()) || s.starts_with("gpkg_") {
        s.insert_str(0, "t_");
    }
    s
}

impl Gpkg {
    pub fn create(path: &Path, table: &str) -> Result<Gpkg> {
        let conn = container(path, include_str!("../../migrations/export/gpkg.sql"))?;
        let srs = |epsg: u32| -> Result<String> {
            Ok(gdal::spatial_ref::SpatialRef::from_epsg(epsg)?.to_wkt()?)
        };
        conn.execute(
            "INSERT INTO gpkg_spatial_ref_sys VALUES
               ('Undefined cartesian SRS', -1, 'NONE', -1, 'undefined', 'undefined cartesian coordinate reference system'),
               ('Undefined geographic SRS', 0, 'NONE', 0, 'undefined', 'undefined geographic coordinate reference system'),
               ('WGS 84 geodetic', 4326, 'EPSG', 4326, ?1, 'longitude/latitude coordinates in decimal degrees on the WGS 84 spheroid'),
               ('WGS 84 / Pseudo-Mercator', 3857, 'EPSG', 3857, ?2, 'Web Mercator')",
            params![srs(4326)?, srs(3857)?],
        )?;
        conn.execute_batch(&format!(
            "CREATE TABLE \"{table}\" (
                id          INTEGER PRIMARY KEY AUTOINCREMENT,
                zoom_level  INTEGER NOT NULL,
                tile_column INTEGER NOT NULL,
                tile_row    INTEGER NOT NULL,
                tile_data   BLOB NOT NULL,
                UNIQUE (zoom_level, tile_column, tile_row))"
        ))?;
        Ok(Gpkg {
            conn,
            table: table.to_string(),
        })
    }

    /// Records the contents (`description` its text, bounds in EPSG:3857 metres), the tile
    /// matrix set and one tile matrix per zoom, and closes the file.
    pub fn finish(
        self,
        identifier: &str,
        description: &str,
        merc: [f64; 4],
        zooms: &[u8],
        tile_px: u32,
    ) -> Result<()> {
        let h = half_world();
        self.conn.execute(
            "INSERT INTO gpkg_contents (table_name, data_type, identifier, description,
                                        min_x, min_y, max_x, max_y, srs_id)
             VALUES (?1, 'tiles', ?2, ?3, ?4, ?5, ?6, ?7, 3857)",
            params![
                self.table,
                identifier,
                description,
                merc[0],
                merc[1],
                merc[2],
                merc[3]
            ],
        )?;
        self.conn.execute(
            "INSERT INTO gpkg_tile_matrix_set VALUES (?1, 3857, ?2, ?3, ?4, ?5)",
            params![self.table, -h, -h, h, h],
        )?;
        for &z in zooms {
            let n = 1i64 << z;
            let px = 2.0 * h / (f64::from(tile_px) * n as f64);
            self.conn.execute(
                "INSERT INTO gpkg_tile_matrix VALUES (?1, ?2, ?3, ?3, ?4, ?4, ?5, ?5)",
                params![self.table, z, n, tile_px, px],
            )?;
        }
        close(self.conn)
    }
}

impl Gpkg {
    /// Stores tile (z, x, y).
    pub fn put(&mut self, z: u8, x: u32, y: u32, data: &[u8]) -> Result<()> {
        self.conn
            .prepare_cached(&format!(
                "INSERT OR REPLACE INTO \"{}\" (zoom_level, tile_column, tile_row, tile_data)
                 VALUES (?1, ?2, ?3, ?4)",
                self.table
            ))?
            .execute(params![z, x, y, data])?;
        Ok(())
    }

    /// Tile (z, x, y), if stored.
    pub fn get(&mut self, z: u8, x: u32, y: u32) -> Result<Option<Vec<u8>>> {
        Ok(self
            .conn
            .prepare_cached(&format!(
                "SELECT tile_data FROM \"{}\"
                 WHERE zoom_level = ?1 AND tile_column = ?2 AND tile_row = ?3",
                self.table
            ))?
            .query_row(params![z, x, y], |r| r.get(0))
            .optional()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gpkg_table_names() {
        assert_eq!(table_name("brighton-2016"), "brighton_2016");
        assert_eq!(table_name("2016"), "t_2016");
        assert_eq!(table_name("gpkg_x"), "t_gpkg_x");
    }
}
