-- How accurately an epoch's imagery is georeferenced: the horizontal radius that holds 95%
-- of its position errors (NSSDA's Accuracy_r, CE95), metres, as `build --map-accuracy-m`
-- states it. A fix is a position in the map's frame and can be no more accurate than the
-- map. NULL: not stated (epochs of older galleries, imports, builds without the flag);
-- readers then assume `store::DEFAULT_MAP_ACCURACY_M`.

ALTER TABLE epochs ADD COLUMN map_accuracy_m REAL;
