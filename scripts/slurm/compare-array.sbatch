#!/bin/bash
# One shard of `dart-vln compare` per array task. Submit with the number of shards as the
# array size, then merge.sbatch with --dependency=afterok:<this job id>:
#
#   jid=$(sbatch --parsable --array=0-3 compare-array.sbatch)
#   sbatch --dependency=afterok:$jid merge.sbatch
#
# Adapt to your cluster: partition/account lines, --cpus-per-task, and these variables
# (exported into the job by sbatch's default --export=ALL):
#   DART_VLN       the dart-vln binary (default: dart-vln on PATH)
#   RESULTS        folder for the shard folders and the merged one (default: results/slurm)
#   TASK, SPLIT    benchmark and split (default: r2r, val_unseen)
#   COMPARE_FLAGS  any further compare flags, e.g. "--variants baseline,decay+anti-loop"
#   DART_VLN_DATA  benchmark data folder (default: ../shared/data from the submit directory)
#SBATCH --job-name=dart-vln-compare
#SBATCH --cpus-per-task=2
#SBATCH --output=slurm-%x-%A_%a.out
set -euo pipefail
: "${DART_VLN:=dart-vln}" "${RESULTS:=results/slurm}" "${TASK:=r2r}" "${SPLIT:=val_unseen}"
K=${SLURM_ARRAY_TASK_ID:?submit as an array job (sbatch --array=0-N-1)}
N=${SLURM_ARRAY_TASK_COUNT:?}
# Each task uses the CPUs it was given; compare's results do not depend on the thread count.
export RAYON_NUM_THREADS=${SLURM_CPUS_PER_TASK:-1}
# shellcheck disable=SC2086 # COMPARE_FLAGS is a list of words
"$DART_VLN" --quiet compare --task "$TASK" --split "$SPLIT" --shard "$K/$N" \
    --out "$RESULTS/shard-$K" ${COMPARE_FLAGS:-} > /dev/null
echo "shard $K/$N done: $RESULTS/shard-$K"
