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
# KINDS picks the query kinds (default "plain camera looked rectified"): plain squares cut
# from the mosaic; camera: the same positions and headings shot through `cut-queries`'
# camera (CAMERA_FLAGS, default tilt up to 10 degrees, footprint told within 15%,
# photometric jitter), evaluated with each query's told footprint, the field of view and
# `--max-tilt-deg $MAX_TILT` (20: the localizer then fits the camera's pose where the
# matches show tilt), the attitude unknown; looked: the same frames with their attitude
# told (`--looks`, each of pitch and roll off by up to LOOK_ERROR degrees, default 1, as
# a flight controller's attitude estimate is; `--look-sigma-deg` LOOK_ERROR / sqrt 3, the
# error's standard deviation); rectified: the
# camera's frames at random headings draped north-up with black no-data corners, evaluated
# with heading 0 (also evaluated: the unrectified random-heading frames of camera and
# looked with their headings known, "random, known": the pair the rectified frames compare
# with, and a looked aircraft's compass). The camera kinds are evaluated on the adapted
# galleries only.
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
KINDS=${KINDS:-plain camera looked rectified}
LOOK_ERROR=${LOOK_ERROR:-1}
# The look's error is drawn after everything else of a shot: the frames do not depend on it.
CAMERA_FLAGS=${CAMERA_FLAGS:---tilt-deg 10 --footprint-error 15 --photometric}
CAMERA_FLAGS+=" --look-error $LOOK_ERROR"
HFOV=${HFOV:-70}
# The camera sets' evaluation is told the camera may lean this far (--max-tilt-deg).
MAX_TILT=${MAX_TILT:-20}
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

# queries SET MOSAIC GALLERY HEADING [KIND]: cuts N queries (kept between runs).
queries() {
    local kind=${5:-plain} dir="$O/q_$1_$4" flags=()
    case $kind in
        camera) dir+=_camera; read -ra flags <<<"$CAMERA_FLAGS --hfov-deg $HFOV" ;;
        rectified) dir+=_rectified; read -ra flags <<<"$CAMERA_FLAGS --hfov-deg $HFOV --rectified" ;;
    esac
    [ -f "$dir/cut.json" ] || {
        rm -rf "$dir"
        $S cut-queries --mosaic "$2" --db "$O/$3.base.sqlite" --n "$N" --heading "$4" \
            --seed "$SEED" "${flags[@]}" -o "$dir" --json > "$O/cut.tmp.json"
        mv "$O/cut.tmp.json" "$dir/cut.json"
    }
    echo "$dir"
}

# evaluate SET MOSAIC GALLERY: every kind asked for.
evaluate() {
    case " $SETS " in *" $1 "*) ;; *) return 0 ;; esac
    case " $KINDS " in *" plain "*) evaluate_plain "$@" ;; esac
    case " $KINDS " in *" camera "*) evaluate_camera "$@" camera ;; esac
    case " $KINDS " in *" looked "*) evaluate_camera "$@" looked ;; esac
    case " $KINDS " in *" rectified "*) evaluate_rectified "$@" ;; esac
    return 0
}

# eval_one OUT DIR GALLERY ARGS...: one evaluation (kept between runs).
eval_one() {
    local out=$1 dir=$2 db=$3
    shift 3
    # eval exits non-zero when some queries could not be located; its report is written
    # (and counts them), so only a missing report stops the run.
    [ -f "$out" ] || $S eval --db "$db" --queries "$dir/queries.csv" \
        --headings "$dir/headings.csv" "$@" "${REFINE[@]}" --json "$out" --quiet > /dev/null \
        || [ -f "$out" ]
}

# The adapted galleries (the camera kinds are evaluated on them only).
adapted_galleries() { for m in "${GALLERIES[@]}"; do [ "$m" = base ] || echo "$m"; done; }

# evaluate_camera SET MOSAIC GALLERY KIND: the camera's frames, each with its told
# footprint; KIND camera (the attitude unknown: the pose is searched) or looked (told).
evaluate_camera() {
    local set=$1 mosaic=$2 g=$3 kind=$4 heading dir model how
    for heading in $HEADINGS; do
        dir=$(queries "$set" "$mosaic" "$g" "$heading" camera)
        if [ "$kind" = looked ]; then
            how=(--looks "$dir/looks.csv" --look-sigma-deg
                "$(python3 -c "print($LOOK_ERROR / 3 ** 0.5)")")
        else
            how=(--max-tilt-deg "$MAX_TILT")
        fi
        local mode=(--known-headings)
        [ "$heading" = random ] && mode=(--rotations 8)
        for model in $(adapted_galleries); do
            eval_one "$O/${set}_${model}_${heading}_$kind.json" "$dir" "$O/$g.$model.sqlite" \
                --footprints "$dir/footprints.csv" --hfov-deg "$HFOV" "${how[@]}" "${mode[@]}"
            # The same frames with their headings known (a compass, a gimbal's yaw).
            if [ "$heading" = random ]; then
                eval_one "$O/${set}_${model}_known_$kind.json" "$dir" "$O/$g.$model.sqlite" \
                    --footprints "$dir/footprints.csv" --hfov-deg "$HFOV" "${how[@]}" \
                    --known-headings
            fi
        done
    done
}

# evaluate_rectified SET MOSAIC GALLERY: random-heading frames rectified north-up.
evaluate_rectified() {
    local set=$1 mosaic=$2 g=$3 dir model
    dir=$(queries "$set" "$mosaic" "$g" random rectified)
    for model in $(adapted_galleries); do
        eval_one "$O/${set}_${model}_known_rectified.json" "$dir" "$O/$g.$model.sqlite" \
            --footprints "$dir/footprints.csv" --known-headings
    done
}

# evaluate_plain SET MOSAIC GALLERY: squares cut from the mosaic.
evaluate_plain() {
    local set=$1 mosaic=$2 g=$3
    for heading in $HEADINGS; do
        local dir
        dir=$(queries "$set" "$mosaic" "$g" "$heading")
        local fp
        fp=$(sed -n 's/.*"footprint_m": *\([0-9.]*\).*/\1/p' "$dir/cut.json")
        local mode=(--known-headings)
        [ "$heading" = random ] && mode=(--rotations 8)
        for model in "${GALLERIES[@]}"; do
            eval_one "$O/${set}_${model}_${heading}.json" "$dir" "$O/$g.$model.sqlite" \
                --footprint-m "$fp" "${mode[@]}"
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

python3 - "$O" "$MODEL" "$SETS" "$HEADINGS" "${GALLERIES[*]}" "$KINDS" <<'EOF'
import json, sys, os
o, model = sys.argv[1], sys.argv[2]
sets_on, headings, galleries = sys.argv[3].split(), sys.argv[4].split(), sys.argv[5].split()
kinds = sys.argv[6].split()
sets = [("naip2015", "NAIP 2009+2010+2014 gallery, 2015 queries"),
        ("naip2020", "NAIP 2009+2010+2014 gallery, 2020 queries"),
        ("xbd2011", "xBD Joplin 2009 QuickBird gallery, 2011 WorldView-2 queries")]
mode = {"north": "known (north-up)", "random": "random, 8 tried", "known": "random, known"}
# (kind, heading mode, file suffix) in the table's order.
runs = [("plain", h, "") for h in headings]
runs += [("camera", h, "_camera") for h in headings]
runs += [("camera", "known", "_camera")] if "random" in headings else []
runs += [("looked", h, "_looked") for h in headings]
runs += [("looked", "known", "_looked")] if "random" in headings else []
runs += [("rectified", "known", "_rectified")]
print("| queries | kind | heading | model | located | R@1 | R@10 | refined | by correlation "
      "| within 5 m | within 10 m | median fix error | p90 | within 2 sigma | ms/query |")
print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
for s, label in [(s, label) for s, label in sets if s in sets_on]:
    for kind, h, suffix in runs:
        if kind not in kinds:
            continue
        for m in galleries:
            f = os.path.join(o, f"{s}_{m}_{h}{suffix}.json")
            if not os.path.exists(f):
                continue
            r = json.load(open(f))
            e, ma = r["error_m"], r["ma_fused"]
            # Shares over all queries: one that could not be located is a miss.
            f = r["evaluated"] / r["queries"]
            cal = (r.get("calibration") or {}).get("all") or {}
            two = cal.get("within_2_sigma")
            # Refined by orientation correlation (where SIFT found no fit, or a contest).
            corr = sum((row.get("refinement") or {}).get("matcher") == "correlation"
                       for row in r["rows"]) / r["queries"]
            print(f"| {label} | {kind} | {mode[h]} "
                  f"| {model if m == 'base' else model + ', ' + m.replace('-s', ', seed ')} "
                  f"| {r['evaluated']}/{r['queries']} "
                  f"| {100 * f * r['recall']['1']:.1f}% | {100 * f * r['recall']['10']:.1f}% "
                  f"| {100 * f * r['refined_share']:.0f}% | {100 * corr:.0f}% "
                  f"| {100 * f * ma['5']:.0f}% "
                  f"| {100 * f * ma['10']:.0f}% "
                  f"| {e['median']:.1f} m | {e['p90']:.1f} m "
                  f"| {'-' if two is None else f'{100 * two:.0f}%'} | {r['ms_per_query']:.0f} |")
EOF
