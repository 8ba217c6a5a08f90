-- Refinement features (`skyfix features`): SIFT keypoints with their descriptors, made once
-- from each epoch's mosaic on a north-up Web Mercator pixel grid, in square blocks. A
-- refinement then takes a candidate's window from the blocks it covers instead of cutting
-- the window from the mosaic and describing it, and a gallery copied without its mosaics
-- (onboard) keeps them.

-- One grid per epoch: its resolution, block layout, the detector settings the features were
-- made with, and the range of blocks a complete run makes.
CREATE TABLE feature_grids (
    epoch_id  INTEGER PRIMARY KEY REFERENCES epochs(id),
    merc_px   REAL NOT NULL,    -- Web Mercator metres per pixel
    block_px  INTEGER NOT NULL, -- side of a block's core, pixels
    margin_px INTEGER NOT NULL, -- context cut around the core for the detector
    margin_m  REAL NOT NULL,    -- ground metres the range reaches beyond the epoch's tiles
    detector  TEXT NOT NULL,
    bx0       INTEGER NOT NULL, -- block range, inclusive; block (bx, by) covers pixels
    by0       INTEGER NOT NULL, -- [bx*block_px, (bx+1)*block_px) east of x = 0 and the
    bx1       INTEGER NOT NULL, -- same rows south of y = 0 (EPSG:3857)
    by1       INTEGER NOT NULL,
    complete  INTEGER NOT NULL DEFAULT 0
);

-- The features of one block's core: `count` records of x, y (f32, pixels of the grid),
-- response (f32) and 128 descriptor bytes, little-endian.
CREATE TABLE feature_blocks (
    epoch_id INTEGER NOT NULL REFERENCES feature_grids(epoch_id) ON DELETE CASCADE,
    bx       INTEGER NOT NULL,
    by       INTEGER NOT NULL,
    count    INTEGER NOT NULL,
    data     BLOB NOT NULL,
    PRIMARY KEY (epoch_id, bx, by)
);

-- A tile added to an epoch (a build that grew the gallery) may lie beyond the blocks its
-- grid made: the grid is no longer complete, so refinement cuts windows again until
-- `skyfix features` makes what is missing (blocks already made are kept).
CREATE TRIGGER tiles_feature_grid_stale AFTER INSERT ON tiles BEGIN
    UPDATE feature_grids SET complete = 0 WHERE epoch_id = new.epoch_id AND complete = 1;
END;
