#!/usr/bin/env bash
# The main job on a real example: build an embedded gallery from the Brighton Beach
# orthophoto in ../shared/data, then look up one of the real drone photos in it.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
cargo build --release --quiet
SKYFIX=target/release/skyfix
DATA=../shared/data/brighton_beach
OUT=${OUT:-target/demo}
mkdir -p "$OUT"
DB="$OUT/brighton.sqlite"
$SKYFIX build --db "$DB" --mosaic "$DATA/ortho/webodm_fixture_orthophoto.tif@2016" \
    --zoom 20 --tile-px 256 --scales 0.75,1,1.25 --spacing-m 5 --fill-rgb 255,255,255 \
    --model default
# Refinement features, made once: locate reads them instead of describing windows.
$SKYFIX features --db "$DB"
$SKYFIX info --db "$DB"
echo
echo "Positions of the drone photos from the gallery alone (EXIF GPS ignored):"
$SKYFIX locate --db "$DB" --no-gps-prior "$DATA"/drone/DJI_00{19..29}.JPG
echo
echo "The same photos as a tracked flight (GeoJSON in $OUT/track.geojson)"
$SKYFIX track --db "$DB" --flight "$DATA/drone" --no-gps-prior > "$OUT/track.geojson"
echo
echo "Evaluation against the photos' EXIF GPS (report, JSON and plots in $OUT/eval):"
mkdir -p "$OUT/eval"
$SKYFIX eval --db "$DB" --queries "$DATA/drone" --json "$OUT/eval/eval.json" \
    --report "$OUT/eval/report.md" --plots "$OUT/eval"
echo
echo "Map tiles for a flight planner and an onboard gallery of the same area:"
$SKYFIX export --db "$DB" --bbox=-180,-85,180,85 --format mbtiles --zoom 16-20 \
    -o "$OUT/brighton.mbtiles" --force
$SKYFIX export --db "$DB" --bbox=-180,-85,180,85 --format gallery -o "$OUT/flight.sqlite" --force
