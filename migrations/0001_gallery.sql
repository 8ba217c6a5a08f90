-- Gallery of satellite tiles: build parameters, epochs and their mosaics, tiles, and the
-- grid cells a build looked at and skipped (too much no-data), so a rerun does no work twice.

CREATE TABLE gallery (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL
) WITHOUT ROWID;

CREATE TABLE epochs (
    id         INTEGER PRIMARY KEY,
    label      TEXT NOT NULL UNIQUE,
    created_at TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%SZ', 'now'))
);

CREATE TABLE mosaics (
    id       INTEGER PRIMARY KEY,
    epoch_id INTEGER NOT NULL REFERENCES epochs(id),
    path     TEXT NOT NULL,
    srs      TEXT NOT NULL,
    width    INTEGER NOT NULL,
    height   INTEGER NOT NULL,
    min_lat  REAL NOT NULL,
    min_lon  REAL NOT NULL,
    max_lat  REAL NOT NULL,
    max_lon  REAL NOT NULL,
    UNIQUE (epoch_id, path)
);

CREATE TABLE tiles (
    id        INTEGER PRIMARY KEY,
    epoch_id  INTEGER NOT NULL REFERENCES epochs(id),
    scale     REAL NOT NULL,
    row       INTEGER NOT NULL,
    col       INTEGER NOT NULL,
    lat       REAL NOT NULL,
    lon       REAL NOT NULL,
    width_m   REAL NOT NULL,
    z         INTEGER NOT NULL,
    x         INTEGER NOT NULL,
    y         INTEGER NOT NULL,
    mosaic_id INTEGER NOT NULL REFERENCES mosaics(id),
    px        INTEGER NOT NULL,
    format    TEXT NOT NULL,
    nodata    REAL NOT NULL,
    image     BLOB NOT NULL,
    UNIQUE (epoch_id, scale, row, col)
);

CREATE TABLE skipped (
    epoch_id INTEGER NOT NULL REFERENCES epochs(id),
    scale    REAL NOT NULL,
    row      INTEGER NOT NULL,
    col      INTEGER NOT NULL,
    nodata   REAL NOT NULL,
    PRIMARY KEY (epoch_id, scale, row, col)
) WITHOUT ROWID;

-- Tile footprints (WGS84 degrees) for nearest-coordinate and region lookups.
CREATE VIRTUAL TABLE tiles_rtree USING rtree(id, min_lon, max_lon, min_lat, max_lat);

CREATE TRIGGER tiles_rtree_delete AFTER DELETE ON tiles BEGIN
    DELETE FROM tiles_rtree WHERE id = old.id;
END;
