-- The rule a build skipped cells of an epoch by: the no-data share above which a cell is
-- skipped (--max-nodata) and the colour that also counts as no-data (--fill-rgb: 'R,G,B',
-- or 'none'). A later build of the epoch must use the same rule, or the gallery would hold
-- cells skipped by one rule and tiles kept by another. NULL for epochs of older galleries
-- and of imports: the first build that extends such an epoch records its rule.

ALTER TABLE epochs ADD COLUMN max_nodata REAL;
ALTER TABLE epochs ADD COLUMN fill_rgb TEXT;
