#!/usr/bin/env bash
# How much a told attitude's error costs: the camera sets of `scripts/crossepoch.sh` (same
# seed, the same frames: the look's error is drawn after everything else) cut again with
# each `--look-error` in ERRORS and evaluated with `--looks` on the adapted galleries that
# crossepoch.sh built in OUT_DIR. Prints one Markdown row per set, heading and error.
#
#   bash scripts/crossepoch.sh target/crossepoch      # first: the galleries
#   ERRORS="0 0.5 2" bash scripts/look_sensitivity.sh target/crossepoch
set -euo pipefail
cd "$(dirname "$0")/.."
S=${SKYFIX:-target/release/skyfix}
O=${1:-target/crossepoch}
D=../shared/data
N=${N:-40}
SEED=${SEED:-7}
ERRORS=${ERRORS:-0 0.5 2}
echo "| set | heading | look error | R@1 | refined | within 5 m | within 10 m | median | p90 | within 2 sigma |"
echo "|---|---|---|---|---|---|---|---|---|---|"
for E in $ERRORS; do
    for set in naip2015 xbd2011; do
        case $set in
            naip2015) m=$(ls "$D"/naip_nd/m_4709963_se_14_1_2015*.tif) g=naip ;;
            xbd2011) m=$D/xbd_joplin/joplin-tornado_00000000_post.tif g=xbd ;;
        esac
        for h in north random; do
            dir=$O/sens_${set}_${h}_e$E
            [ -f "$dir/queries.csv" ] || $S cut-queries --mosaic "$m" --db "$O/$g.base.sqlite" \
                --n "$N" --heading "$h" --seed "$SEED" --tilt-deg 10 --footprint-error 15 \
                --photometric --look-error "$E" --hfov-deg 70 -o "$dir" --quiet
            mode=(--known-headings)
            [ "$h" = random ] && mode=(--rotations 8)
            # The error's standard deviation (uniform within ±E), at least 0.05 degrees.
            sigma=$(python3 -c "print(max($E / 3 ** 0.5, 0.05))")
            out=$O/${set}_adapted_${h}_looked_e$E.json
            [ -f "$out" ] || $S eval --db "$O/$g.adapted.sqlite" --queries "$dir/queries.csv" \
                --headings "$dir/headings.csv" --footprints "$dir/footprints.csv" --hfov-deg 70 \
                --looks "$dir/looks.csv" --look-sigma-deg "$sigma" "${mode[@]}" \
                --json "$out" --quiet > /dev/null || [ -f "$out" ]
            python3 - "$out" "$E" "$set" "$h" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
f, ma, e = r["evaluated"] / r["queries"], r["ma_fused"], r["error_m"]
two = ((r.get("calibration") or {}).get("all") or {}).get("within_2_sigma", 0)
print(f"| {sys.argv[3]} | {sys.argv[4]} | ±{sys.argv[2]} | {100 * f * r['recall']['1']:.1f}% "
      f"| {100 * f * r['refined_share']:.0f}% | {100 * f * ma['5']:.0f}% | {100 * f * ma['10']:.0f}% "
      f"| {e['median']:.1f} m | {e['p90']:.1f} m | {100 * two:.0f}% |")
PY
        done
    done
done
