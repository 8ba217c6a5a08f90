-- MBTiles 1.3 (https://github.com/mapbox/mbtiles-spec/blob/master/1.3/spec.md): the two
-- tables the spec defines and the index it recommends; nothing else (no extensions).

PRAGMA application_id = 0x4d504258;

CREATE TABLE metadata (name TEXT, value TEXT);

CREATE TABLE tiles (
    zoom_level  INTEGER,
    tile_column INTEGER,
    tile_row    INTEGER,
    tile_data   BLOB
);

CREATE UNIQUE INDEX tile_index ON tiles (zoom_level, tile_column, tile_row);
