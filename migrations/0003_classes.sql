-- A class label per tile (DenseUAV's sampling-point folder name): queries of the same class
-- are the true matches when a gallery is evaluated the way DenseUAV evaluates it. NULL for
-- tiles cut from mosaics, whose matches are judged by distance instead.

ALTER TABLE tiles ADD COLUMN class TEXT;

CREATE INDEX tiles_class ON tiles(class) WHERE class IS NOT NULL;
