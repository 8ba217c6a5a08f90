#!/usr/bin/env bash
# The calibration of the fixes' sigmas (src/localize/accuracy.rs, docs/accuracy.md): eval
# reports on the FIT sets, the constants fitted on them, then the CHECK sets, which no fit
# has seen (other years, other query places, other headings).
#
#   bash scripts/calibrate.sh [OUT_DIR]     # default target/calibrate; N=40 queries a set
#   STEP=check bash scripts/calibrate.sh    # only the check sets (after committing a fit)
#
# FIT (seed 7):    NAIP 2009+2010+2014 gallery, 2015 queries, north-up and random heading;
#                  xBD Joplin 2009 gallery, 2011 queries, north-up;
#                  and the test suite's sets (tests/crossepoch.rs): a NAIP 2009+2014 gallery
#                  at 300 m, 2020 queries (seeds 7 and 8), xBD 2011 (seeds 3 and 4), 20 each.
# CHECK (seed 11): NAIP 2020 queries, north-up and random; xBD 2011 at random headings
#                  (other places than the fit's); each gallery as built and adapted.
# Refinement runs without a time budget, so the figures do not depend on the machine's load.
set -euo pipefail
cd "$(dirname "$0")/.."
O=${1:-target/calibrate}
N=${N:-40}
STEP=${STEP:-all}
if [ -z "${SKYFIX:-}" ]; then
    cargo build --release --quiet
fi
export SKYFIX=${SKYFIX:-target/release/skyfix} N REFINE_BUDGET_MS=0
mkdir -p "$O/fit" "$O/check"
# The reports are made anew each run (the binary may have changed); queries are kept.
run() { # DIR SEED SETS HEADINGS
    rm -f "$1"/"$3"_*.json
    SEED=$2 SETS=$3 HEADINGS=$4 bash scripts/crossepoch.sh "$1" > "$1/table-$3-$4.md"
}
# The galleries are built once (in fit/) and shared with check/.
share() {
    for g in "$O"/fit/*.sqlite; do
        [ -e "$g" ] && ln -sf "$(realpath "$g")" "$O/check/$(basename "$g")"
    done
}
# The test suite's sets: gallery (built and adapted once), queries, eval reports in fit/.
suite() { # NAME GALLERY_ARGS -- then: MOSAIC HIT_M N:SEED R:SEED
    local name=$1 db="$O/suite/$1.sqlite"
    shift
    local args=()
    while [ "$1" != -- ]; do args+=("$1"); shift; done
    shift
    local mosaic=$1 hit=$2
    shift 2
    mkdir -p "$O/suite"
    if [ ! -f "$db" ]; then
        $SKYFIX build --db "$db.tmp" "${args[@]}" --quiet
        $SKYFIX adapt --db "$db.tmp" --json -q > "$O/suite/$name.adapt.json"
        mv "$db.tmp" "$db"
    fi
    local spec heading seed q fp mode
    for spec in "$@"; do
        heading=${spec%:*} seed=${spec#*:} q="$O/suite/q_${name}_$heading"
        [ -f "$q/cut.json" ] || {
            rm -rf "$q"
            $SKYFIX cut-queries --mosaic "$mosaic" --db "$db" --n 20 --heading "$heading" \
                --seed "$seed" -o "$q" --json > "$O/suite/cut.tmp.json"
            mv "$O/suite/cut.tmp.json" "$q/cut.json"
        }
        fp=$(sed -n 's/.*"footprint_m": *\([0-9.]*\).*/\1/p' "$q/cut.json")
        mode=(--known-headings)
        [ "$heading" = random ] && mode=(--rotations 8)
        $SKYFIX eval --db "$db" --queries "$q/queries.csv" --headings "$q/headings.csv" \
            --footprint-m "$fp" --hit-m "$hit" "${mode[@]}" --json "$O/fit/suite_${name}_$heading.json" \
            --quiet > /dev/null
    done
}
if [ "$STEP" != check ]; then
    run "$O/fit" 7 naip2015 "north random"
    run "$O/fit" 7 xbd2011 north
    D=../shared/data
    suite naip --mosaic "$D/naip_nd/m_4709963_se_14_1_20090818.tif@2009" \
        --mosaic "$D/naip_nd/m_4709963_se_14_1_20140720.tif@2014" --zoom 15 --tile-px 256 \
        --scales 1 --spacing-m 300 -- "$D/naip_nd/m_4709963_se_14_1_20200831.tif" 300 \
        north:7 random:8
    suite xbd --mosaic "$D/xbd_joplin/joplin-tornado_00000000_pre.tif@2009" --zoom 18 \
        --tile-px 224 --scales 1 --spacing-m 20 -- \
        "$D/xbd_joplin/joplin-tornado_00000000_post.tif" 20 north:3 random:4
    echo "## fitted on $O/fit"
    python3 scripts/calibrate.py fit "$O/fit"
fi
if [ "$STEP" != fit ]; then
    share
    run "$O/check" 11 naip2020 "north random"
    run "$O/check" 11 xbd2011 random
    echo "## checked on $O/check"
    python3 scripts/calibrate.py check "$O/check"
    python3 scripts/calibrate.py pooled "$O/check"
fi
