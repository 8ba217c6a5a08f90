-- Models made by `skyfix adapt`: the transform each one fitted on the gallery (a VLAD
-- vocabulary, projections of the global vector and of the patch descriptors; its sha256 is
-- in the model's manifest), what it was fitted on, and the patch descriptors such a model
-- keeps per tile for geometric verification (grid x grid x dim int8 values, row-major).

CREATE TABLE transforms (
    model_id  TEXT PRIMARY KEY REFERENCES models(id),
    sha256    TEXT NOT NULL,
    data      BLOB NOT NULL,
    fitted_on TEXT NOT NULL
);

CREATE TABLE patches (
    tile_id  INTEGER NOT NULL REFERENCES tiles(id) ON DELETE CASCADE,
    model_id TEXT NOT NULL REFERENCES models(id),
    grid     INTEGER NOT NULL,
    dim      INTEGER NOT NULL,
    data     BLOB NOT NULL,
    PRIMARY KEY (model_id, tile_id)
) WITHOUT ROWID;
