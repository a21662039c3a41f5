#!/bin/bash
# Merges the shard folders written by compare-array.sbatch into one run's results
# ($RESULTS/merged: the same summary.json, tables, trajectories and figures as one process).
# Submit with --dependency=afterok:<array job id> so it starts once every shard succeeded.
#SBATCH --job-name=dart-vln-merge
#SBATCH --cpus-per-task=1
#SBATCH --output=slurm-%x-%j.out
set -euo pipefail
: "${DART_VLN:=dart-vln}" "${RESULTS:=results/slurm}"
shopt -s nullglob
shards=("$RESULTS"/shard-*)
(( ${#shards[@]} > 0 )) || { echo "no shard folders in $RESULTS" >&2; exit 1; }
"$DART_VLN" --quiet merge --out "$RESULTS/merged" "${shards[@]}" > /dev/null
echo "merged ${#shards[@]} shards into $RESULTS/merged"
