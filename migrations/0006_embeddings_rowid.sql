-- The embeddings table becomes an ordinary rowid table. WITHOUT ROWID stores rows in an
-- index b-tree, whose cells hold at most about a quarter of a page: a 384-d f32 vector
-- (1536 bytes) spilled its last ~530 bytes to an overflow page of its own, so every
-- vector took more than a page (4.7 KB for 1.5 KB of data). In a rowid table's leaf the
-- whole row fits, two or more to a page. Same columns, same key (now a unique index),
-- same values: the vectors are copied as they are.
CREATE TABLE embeddings_rowid (
    tile_id  INTEGER NOT NULL REFERENCES tiles(id) ON DELETE CASCADE,
    model_id TEXT NOT NULL REFERENCES models(id),
    vector   BLOB NOT NULL,
    PRIMARY KEY (model_id, tile_id)
);
INSERT INTO embeddings_rowid (tile_id, model_id, vector)
    SELECT tile_id, model_id, vector FROM embeddings ORDER BY model_id, tile_id;
DROP TABLE embeddings;
ALTER TABLE embeddings_rowid RENAME TO embeddings;
