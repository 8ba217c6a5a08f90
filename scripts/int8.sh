#!/usr/bin/env bash
# f32 against the int8 (dynamic), static int8 and bf16 DINOv2-S, side by side in one run,
# behind the README's tables:
# `skyfix embed` tiles/s on the same galleries (Brighton, then NAIP, the models in turn, the
# order rotated every round, so a change in the load of this shared machine hits all alike), Brighton
# retrieval and refined median error (the drone folder, truth = EXIF GPS; refinement with
# no time budget, so the machine's load cannot change what it finds), and NAIP same-epoch
# R@1 (queries cut from the gallery's own 2009 mosaic, north-up with the heading known and
# at random headings with 8 tried).
#
#   bash scripts/int8.sh [OUT_DIR]          # N=200 NAIP queries, SEED=7, ROUNDS=2
#   TAGS="f32 bf16" bash scripts/int8.sh    # f32 and the bf16 model only (f32 comes first;
#                                           # a tag T is the model dinov2-vits14-T)
#
# Writes OUT_DIR/*.json (embed and eval reports) and prints a Markdown table.
set -euo pipefail
cd "$(dirname "$0")/.."
# SKYFIX=path/to/skyfix measures that binary instead of a fresh release build.
if [ -z "${SKYFIX:-}" ]; then
    cargo build --release --quiet
fi
S=${SKYFIX:-target/release/skyfix}
D=../shared/data
O=${1:-target/int8}
N=${N:-200}
SEED=${SEED:-7}
ROUNDS=${ROUNDS:-2}
read -r -a TAGS <<<"${TAGS:-f32 int8 int8-static bf16}"
[ "${TAGS[0]}" = f32 ] || { echo "int8.sh: TAGS must start with f32 (the reference)" >&2; exit 2; }
mkdir -p "$O"
NAIP2009=$(ls "$D"/naip_nd/m_4709963_se_14_1_2009*.tif)
DRONE=$D/brighton_beach/drone

# base NAME ARGS...: a gallery without embeddings, built once.
base() {
    local name=$1
    shift
    if [ ! -f "$O/$name.base.sqlite" ]; then
        rm -f "$O/$name.tmp.sqlite"*
        $S build --db "$O/$name.tmp.sqlite" "$@" --quiet
        mv "$O/$name.tmp.sqlite" "$O/$name.base.sqlite"
    fi
}
base brighton --mosaic "$D/brighton_beach/ortho/webodm_fixture_orthophoto.tif@2016" \
    --tile-px 256 --scales 0.75,1,1.25 --spacing-m 5 --fill-rgb 255,255,255
base naip --mosaic "$NAIP2009@2009" --zoom 15 --tile-px 256 --scales 1 --spacing-m 200

# embed NAME TAG ROUND: a fresh copy of the base gallery embedded with the TAG model (timed
# every run; the last round's copy is the one evaluated).
embed() {
    local model=default
    [ "$2" = f32 ] || model=dinov2-vits14-$2
    rm -f "$O/$1.$2.sqlite"*
    cp "$O/$1.base.sqlite" "$O/$1.$2.sqlite"
    $S embed --db "$O/$1.$2.sqlite" --model "$model" --quiet --json > "$O/embed_$1_$2_$3.json"
}
# ROUNDS rounds over both galleries, the models' order rotated by one every round.
for r in $(seq 1 "$ROUNDS"); do
    k=$(((r - 1) % ${#TAGS[@]}))
    order=("${TAGS[@]:$k}" "${TAGS[@]:0:$k}")
    for g in brighton naip; do
        for tag in "${order[@]}"; do embed "$g" "$tag" "$r"; done
    done
done

# NAIP queries from the gallery's own epoch (kept between runs).
for heading in north random; do
    dir="$O/q_naip2009_$heading"
    [ -f "$dir/cut.json" ] || {
        rm -rf "$dir"
        $S cut-queries --mosaic "$NAIP2009" --db "$O/naip.base.sqlite" --n "$N" \
            --heading "$heading" --seed "$SEED" -o "$dir" --json > "$O/cut.tmp.json"
        mv "$O/cut.tmp.json" "$dir/cut.json"
    }
done

for tag in "${TAGS[@]}"; do
    g="$O/brighton.$tag.sqlite"
    $S eval --db "$g" --queries "$DRONE" --no-refine --json "$O/brighton_${tag}_retrieval.json" --quiet > /dev/null
    $S eval --db "$g" --queries "$DRONE" --refine-budget-ms 0 --json "$O/brighton_${tag}_refined.json" --quiet > /dev/null
    for heading in north random; do
        dir="$O/q_naip2009_$heading"
        fp=$(sed -n 's/.*"footprint_m": *\([0-9.]*\).*/\1/p' "$dir/cut.json")
        mode=(--known-headings)
        [ "$heading" = random ] && mode=(--rotations 8)
        $S eval --db "$O/naip.$tag.sqlite" --queries "$dir/queries.csv" --headings "$dir/headings.csv" \
            --footprint-m "$fp" "${mode[@]}" --no-refine --json "$O/naip_${tag}_$heading.json" --quiet > /dev/null
    done
done

ROUNDS=$ROUNDS TAGS="${TAGS[*]}" python3 - "$O" <<'EOF'
import json, os, sys
o = sys.argv[1]
j = lambda n: json.load(open(os.path.join(o, n)))
rounds = int(os.environ.get("ROUNDS", "2"))
tags = os.environ["TAGS"].split()
others = tags[1:]
# The embedding pipeline (read, decode, pre-process, infer, write), model load apart.
secs = lambda r: r["seconds"] - r["load_seconds"]
print("| `skyfix embed`, tiles/s | " + " | ".join(tags) + " | "
      + " | ".join(f"{t} / f32 (per round)" for t in others) + " |")
print("|---" * (1 + len(tags) + len(others)) + "|")
for g, label in (("brighton", "Brighton"), ("naip", "NAIP 2009")):
    runs = {t: [j(f"embed_{g}_{t}_{r}.json") for r in range(1, rounds + 1)] for t in tags}
    n = runs["f32"][0]["embedded"]
    assert all(x["embedded"] == n for v in runs.values() for x in v), runs
    rate = {t: n * rounds / sum(secs(x) for x in v) for t, v in runs.items()}
    ratio = lambda t: f"{rate[t] / rate['f32']:.2f}x (" + ", ".join(
        f"{secs(f) / secs(i):.2f}x" for f, i in zip(runs["f32"], runs[t])) + ")"
    print(f"| {label}, {n} tiles, {rounds} rounds | " + " | ".join(f"{rate[t]:.2f}" for t in tags)
          + " | " + " | ".join(ratio(t) for t in others) + " |")
print()
print("| | " + " | ".join(tags) + " | " + " | ".join(f"{t} - f32" for t in others) + " |")
print("|---" * (1 + len(tags) + len(others)) + "|")
def row(label, vals, unit="", fmt="{:.1f}"):
    f = vals[0]
    print(f"| {label} | " + " | ".join(fmt.format(v) + unit for v in vals) + " | "
          + " | ".join(fmt.format(v - f) + unit for v in vals[1:]) + " |")
ret = [j(f"brighton_{t}_retrieval.json") for t in tags]
ref = [j(f"brighton_{t}_refined.json") for t in tags]
row(f"Brighton R@1 ({ret[0]['evaluated']} photos, hit = within {ret[0]['hit']['threshold_m']:g} m)",
    [100 * r["recall"]["1"] for r in ret], "%")
row("Brighton retrieval median error (`--no-refine`)", [r["error_m"]["median"] for r in ret], " m", "{:.2f}")
row("Brighton refined median error", [r["error_m"]["median"] for r in ref], " m", "{:.2f}")
row("Brighton refined photos", [100 * r["refined_share"] for r in ref], "%", "{:.0f}")
for h, label in (("north", "north-up, heading known"), ("random", "random heading, 8 tried")):
    rs = [j(f"naip_{t}_{h}.json") for t in tags]
    row(f"NAIP same-epoch R@1 ({rs[0]['evaluated']} queries, {label}, hit = within {rs[0]['hit']['threshold_m']:g} m)",
        [100 * r["recall"]["1"] for r in rs], "%")
    row(f"NAIP same-epoch median error ({label})", [r["error_m"]["median"] for r in rs], " m")
EOF
