#!/usr/bin/env bash
# The calibration of the fixes' sigmas (src/localize/accuracy.rs, docs/accuracy.md): eval
# reports on the FIT sets, the constants fitted on them, then the CHECK sets, which no fit
# has seen (other years, other query places, other headings).
#
#   bash scripts/calibrate.sh [OUT_DIR]     # default target/calibrate; N=40 queries a set
#   STEP=check bash scripts/calibrate.sh    # only the check sets (after committing a fit)
#
# FIT (seed 7):    NAIP 2009+2010+2014 gallery, 2015 queries, north-up and random heading;
#                  xBD Joplin 2009 gallery, 2011 queries, north-up.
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
if [ "$STEP" != check ]; then
    run "$O/fit" 7 naip2015 "north random"
    run "$O/fit" 7 xbd2011 north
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
