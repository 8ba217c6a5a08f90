-- Image embeddings per (tile, model). A model is known by its manifest id; its dim and the
-- sha256 of its ONNX file are recorded so a different model under the same id is refused.
-- `generation` grows with every committed batch, so caches of the vectors can tell they
-- are stale.

CREATE TABLE models (
    id          TEXT PRIMARY KEY,
    dim         INTEGER NOT NULL,
    file_sha256 TEXT NOT NULL,
    manifest    TEXT NOT NULL,
    generation  INTEGER NOT NULL DEFAULT 0,
    created_at  TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%SZ', 'now'))
);

CREATE TABLE embeddings (
    tile_id  INTEGER NOT NULL REFERENCES tiles(id) ON DELETE CASCADE,
    model_id TEXT NOT NULL REFERENCES models(id),
    vector   BLOB NOT NULL,
    PRIMARY KEY (model_id, tile_id)
) WITHOUT ROWID;
