#!/usr/bin/env bash
# Cross-epoch measurement behind the README's table: galleries from older epochs, queries
# cut from a newer epoch or another sensor, the default model against the same gallery
# after `skyfix adapt`, north-up (heading known) and at random headings (8 tried).
#
#   bash scripts/crossepoch.sh [OUT_DIR]      # N=40 queries per set, SEED=7
#   MODEL=dinov2-vits14-int8 bash scripts/crossepoch.sh   # the galleries embedded with
#                                             # another model (default OUT_DIR target/crossepoch-MODEL)
#   SETS=naip2015 HEADINGS=random SEEDS="1 2 3" N=1000 NO_REFINE=1 BASE=0 SEED=11 \
#       bash scripts/crossepoch.sh target/xe-f32  # one set, one heading, three adapt fits,
#                                             # R@1 only (no refinement, no fix errors)
#
# SETS (naip2015 naip2020 xbd2011) and HEADINGS (north random) pick what is evaluated;
# SEEDS lists the `adapt --seed`s fitted on copies of each base gallery (1, adapt's default,
# is <gallery>.adapted.sqlite, seed S <gallery>.adapted-sS.sqlite); NO_REFINE=1 evaluates
# with --no-refine, REFINE_BUDGET_MS=0 refines without a time budget (fix errors that do
# not depend on the machine's load); BASE=0 leaves the unadapted galleries unevaluated.
# Writes OUT_DIR/<set>_<model>_<heading>.json (eval reports; model is base, adapted or
# adapted-sS) and prints a Markdown table. `scripts/paired.py A B` compares two such folders
# query by query (another model's run on the same queries).
set -euo pipefail
cd "$(dirname "$0")/.."
# SKYFIX=path/to/skyfix measures that binary instead of a fresh release build.
if [ -z "${SKYFIX:-}" ]; then
    cargo build --release --quiet
fi
S=${SKYFIX:-target/release/skyfix}
D=../shared/data
MODEL=${MODEL:-default}
if [ "$MODEL" = default ]; then
    O=${1:-target/crossepoch}
else
    O=${1:-target/crossepoch-$MODEL}
fi
N=${N:-40}
SEED=${SEED:-7}
SETS=${SETS:-naip2015 naip2020 xbd2011}
HEADINGS=${HEADINGS:-north random}
SEEDS=${SEEDS:-1}
REFINE=()
[ -n "${NO_REFINE:-}" ] && REFINE=(--no-refine)
[ -n "${REFINE_BUDGET_MS:-}" ] && REFINE+=(--refine-budget-ms "$REFINE_BUDGET_MS")
mkdir -p "$O"

# adapted SEED: the name of the gallery adapted with that seed.
adapted() { if [ "$1" = 1 ]; then echo adapted; else echo "adapted-s$1"; fi; }
# The galleries evaluated: base (unless BASE=0), then one adapted per seed.
GALLERIES=()
[ "${BASE:-1}" = 0 ] || GALLERIES=(base)
for s in $SEEDS; do GALLERIES+=("$(adapted "$s")"); done

naip() { ls "$D"/naip_nd/m_4709963_se_14_1_"$1"*.tif; }

# gallery NAME ARGS...: built once with $MODEL, then copied and adapted (on the same backbone).
gallery() {
    local name=$1
    shift
    if [ ! -f "$O/$name.base.sqlite" ]; then
        $S build --db "$O/$name.tmp.sqlite" "$@" --model "$MODEL" --quiet
        mv "$O/$name.tmp.sqlite" "$O/$name.base.sqlite"
    fi
    local seed a
    for seed in $SEEDS; do
        a=$(adapted "$seed")
        [ -f "$O/$name.$a.sqlite" ] && continue
        cp "$O/$name.base.sqlite" "$O/$name.tmp.sqlite"
        $S adapt --db "$O/$name.tmp.sqlite" --model "$MODEL" --seed "$seed" --json --quiet \
            > "$O/$name.$a.json"
        mv "$O/$name.tmp.sqlite" "$O/$name.$a.sqlite"
    done
}

# queries SET MOSAIC GALLERY HEADING: cuts N queries (kept between runs).
queries() {
    local dir="$O/q_$1_$4"
    [ -f "$dir/cut.json" ] || {
        rm -rf "$dir"
        $S cut-queries --mosaic "$2" --db "$O/$3.base.sqlite" --n "$N" --heading "$4" \
            --seed "$SEED" -o "$dir" --json > "$O/cut.tmp.json"
        mv "$O/cut.tmp.json" "$dir/cut.json"
    }
    echo "$dir"
}

# evaluate SET MOSAIC GALLERY
evaluate() {
    local set=$1 mosaic=$2 g=$3
    case " $SETS " in *" $set "*) ;; *) return 0 ;; esac
    for heading in $HEADINGS; do
        local dir
        dir=$(queries "$set" "$mosaic" "$g" "$heading")
        local fp
        fp=$(sed -n 's/.*"footprint_m": *\([0-9.]*\).*/\1/p' "$dir/cut.json")
        local mode=(--known-headings)
        [ "$heading" = random ] && mode=(--rotations 8)
        for model in "${GALLERIES[@]}"; do
            local out="$O/${set}_${model}_${heading}.json"
            [ -f "$out" ] || $S eval --db "$O/$g.$model.sqlite" --queries "$dir/queries.csv" \
                --headings "$dir/headings.csv" --footprint-m "$fp" "${mode[@]}" \
                "${REFINE[@]}" --json "$out" --quiet > /dev/null
        done
    done
}

# Only the galleries the chosen sets query are built.
case " $SETS " in *" naip"*)
    gallery naip --mosaic "$(naip 2009)@2009" --mosaic "$(naip 2010)@2010" \
        --mosaic "$(naip 2014)@2014" --zoom 15 --tile-px 256 --scales 1 --spacing-m 200 ;;
esac
case " $SETS " in *" xbd"*)
    gallery xbd --mosaic "$D/xbd_joplin/joplin-tornado_00000000_pre.tif@2009" \
        --zoom 18 --tile-px 224 --scales 1 --spacing-m 20 ;;
esac

evaluate naip2015 "$(naip 2015)" naip
evaluate naip2020 "$(naip 2020)" naip
evaluate xbd2011 "$D/xbd_joplin/joplin-tornado_00000000_post.tif" xbd

python3 - "$O" "$MODEL" "$SETS" "$HEADINGS" "${GALLERIES[*]}" <<'EOF'
import json, sys, os
o, model = sys.argv[1], sys.argv[2]
sets_on, headings, galleries = sys.argv[3].split(), sys.argv[4].split(), sys.argv[5].split()
sets = [("naip2015", "NAIP 2009+2010+2014 gallery, 2015 queries"),
        ("naip2020", "NAIP 2009+2010+2014 gallery, 2020 queries"),
        ("xbd2011", "xBD Joplin 2009 QuickBird gallery, 2011 WorldView-2 queries")]
print("| queries | heading | model | R@1 | R@10 | refined | median fix error | p90 | ms/query |")
print("|---|---|---|---|---|---|---|---|---|")
for s, label in [(s, label) for s, label in sets if s in sets_on]:
    for h in headings:
        for m in galleries:
            r = json.load(open(os.path.join(o, f"{s}_{m}_{h}.json")))
            e = r["error_m"]
            print(f"| {label} | {'known (north-up)' if h == 'north' else 'random, 8 tried'} "
                  f"| {model if m == 'base' else model + ', ' + m.replace('-s', ', seed ')} "
                  f"| {100 * r['recall']['1']:.1f}% | {100 * r['recall']['10']:.1f}% "
                  f"| {100 * r['refined_share']:.0f}% | {e['median']:.1f} m | {e['p90']:.1f} m "
                  f"| {r['ms_per_query']:.0f} |")
EOF
