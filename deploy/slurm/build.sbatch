#!/usr/bin/env bash
# One shard of a skyfix plan per array task: task K builds shard K into $OUT/K.sqlite.
#
#   n=$(skyfix plan ... -o plan.json --json | jq '.shards | length')
#   PLAN=$PWD/plan.json OUT=$PWD/shards sbatch --array=0-$((n - 1)) deploy/slurm/build.sbatch
#   skyfix catalog -o region.catalog shards/*.sqlite
#
# Environment (sbatch passes the submitting shell's by default):
#   PLAN    the plan file (required); every node must read it, its mosaics and its model
#           (a shared file system, or GDAL paths such as /vsis3/ and /vsicurl/ in the plan)
#   OUT     the folder the shards go to (required; shared, made if missing)
#   SKYFIX  the skyfix binary (default: skyfix on PATH)
# A task killed or requeued (--requeue, preemption) resumes its shard where it stopped;
# rerunning the whole array rebuilds nothing that is complete.
#SBATCH --job-name=skyfix-build
#SBATCH --cpus-per-task=2
#SBATCH --output=skyfix-build-%A_%a.out
set -euo pipefail

: "${PLAN:?set PLAN to the plan file}"
: "${OUT:?set OUT to the folder for the shards}"
: "${SLURM_ARRAY_TASK_ID:?submit as an array: sbatch --array=0-N ...}"
skyfix=${SKYFIX:-skyfix}
k=$SLURM_ARRAY_TASK_ID

mkdir -p "$OUT"
echo "skyfix-build: shard $k of $PLAN on $(hostname) into $OUT/$k.sqlite"
exec "$skyfix" build --plan "$PLAN" --shard "$k" --db "$OUT/$k.sqlite" --quiet
