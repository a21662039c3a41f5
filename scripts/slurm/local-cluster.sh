#!/usr/bin/env bash
# A real Slurm run on one machine: starts a single-node cluster (munge, slurmctld and slurmd on
# this host, Debian's slurm-wlm and munge packages), submits `compare --shard K/N` as an array
# job (compare-array.sbatch) and a merge job that depends on it (merge.sbatch,
# --dependency=afterok), waits, checks that the merged results equal a single-process run, and
# shuts the cluster down. Needs root (apt-get, daemons). Nothing is left running.
#
#   scripts/slurm/local-cluster.sh [SHARDS] [-- COMPARE_FLAGS...]
#   scripts/slurm/local-cluster.sh 4 -- --variants baseline,decay+anti-loop --limit 200
#
# Environment: TASK, SPLIT (default r2r, val_unseen); DART_VLN (default
# target/release/dart-vln, built if missing); WORK (scratch folder, default a new one in /tmp);
# DART_VLN_DATA (default ../shared/data beside the checkout).
set -euo pipefail
cd "$(dirname "$0")/../.."
REPO=$PWD
SHARDS=${1:-4}
shift $(( $# > 0 ? 1 : 0 ))
[[ "${1:-}" == "--" ]] && shift
COMPARE_FLAGS="$*"
TASK=${TASK:-r2r}
SPLIT=${SPLIT:-val_unseen}
WORK=${WORK:-$(mktemp -d /tmp/dart-vln-slurm.XXXXXX)}
DART_VLN=${DART_VLN:-$REPO/target/release/dart-vln}
export DART_VLN_DATA=${DART_VLN_DATA:-$(cd "$REPO/.." && pwd)/shared/data}
log() { printf '[slurm-run %s] %s\n' "$(date +%T)" "$*"; }

[[ -x $DART_VLN ]] || cargo build --release -p dart-vln
if ! command -v slurmctld > /dev/null || ! command -v munged > /dev/null; then
    log "installing slurm-wlm and munge (Debian packages)"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq > /dev/null
    apt-get install -y -qq slurm-wlm munge > /dev/null
fi
log "slurm $(slurmctld -V | awk '{print $2}'), munge $(munged -V | awk '{print $1}' | cut -d- -f2)"

# --- the cluster: everything under $WORK, found through SLURM_CONF ------------------------
HOST=$(hostname -s)
CPUS=$(nproc)
MEM_MB=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 - 512 ))
mkdir -p "$WORK"/{state,spool,log,results}
export SLURM_CONF=$WORK/slurm.conf
cat > "$SLURM_CONF" <<EOF
ClusterName=dartvln
SlurmctldHost=$HOST
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
StateSaveLocation=$WORK/state
SlurmdSpoolDir=$WORK/spool
SlurmctldPidFile=$WORK/slurmctld.pid
SlurmdPidFile=$WORK/slurmd.pid
SlurmctldLogFile=$WORK/log/slurmctld.log
SlurmdLogFile=$WORK/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
MpiDefault=none
ReturnToService=2
MinJobAge=3600
NodeName=$HOST CPUs=$CPUS RealMemory=$MEM_MB State=UNKNOWN
PartitionName=local Nodes=$HOST Default=YES MaxTime=INFINITE State=UP
EOF

STARTED_MUNGE=
shutdown() {
    set +e
    if [[ -f $WORK/slurmctld.pid ]]; then scancel --quiet --user=root 2> /dev/null; fi
    for d in slurmd slurmctld; do
        if [[ -f $WORK/$d.pid ]]; then
            pid=$(cat "$WORK/$d.pid")
            kill "$pid" 2> /dev/null
            for _ in $(seq 50); do kill -0 "$pid" 2> /dev/null || break; sleep 0.2; done
            kill -9 "$pid" 2> /dev/null
            rm -f "$WORK/$d.pid"
        fi
    done
    if [[ -n $STARTED_MUNGE ]]; then
        pid=$(cat /run/munge/munged.pid 2> /dev/null)
        [[ -n $pid ]] && kill "$pid" 2> /dev/null
        for _ in $(seq 50); do [[ -n $pid ]] && kill -0 "$pid" 2> /dev/null || break; sleep 0.2; done
    fi
    log "cluster stopped"
}
trap shutdown EXIT

if ! munge -n < /dev/null > /dev/null 2>&1; then
    [[ -s /etc/munge/munge.key ]] || mungekey --create --keyfile=/etc/munge/munge.key
    chown munge:munge /etc/munge/munge.key && chmod 400 /etc/munge/munge.key
    mkdir -p /run/munge && chown munge:munge /run/munge && chmod 755 /run/munge
    runuser -u munge -- /usr/sbin/munged
    STARTED_MUNGE=1
fi
munge -n < /dev/null | unmunge > /dev/null
slurmctld -i
slurmd
for _ in $(seq 60); do
    state=$(sinfo -h -n "$HOST" -o %T 2> /dev/null || true)
    [[ $state == idle ]] && break
    sleep 1
done
[[ $state == idle ]] || { log "node $HOST is '$state', not idle"; tail -20 "$WORK"/log/*.log; exit 1; }
log "cluster up: node $HOST, $CPUS CPUs, partition local"

# --- the array job and the dependent merge -------------------------------------------------
RESULTS=$WORK/results
export DART_VLN RESULTS TASK SPLIT COMPARE_FLAGS
t0=$(date +%s)
aid=$(sbatch --parsable --array=0-$((SHARDS - 1)) --chdir="$REPO" \
    --output="$WORK/log/%x-%A_%a.out" scripts/slurm/compare-array.sbatch)
mid=$(sbatch --parsable --dependency=afterok:"$aid" --chdir="$REPO" \
    --output="$WORK/log/%x-%j.out" scripts/slurm/merge.sbatch)
log "submitted array job $aid ($SHARDS shards of $TASK $SPLIT ${COMPARE_FLAGS:-all variants}) and merge job $mid (afterok:$aid)"
while [[ -n $(squeue -h -j "$aid,$mid" 2> /dev/null) ]]; do sleep 2; done
t1=$(date +%s)
states=$(scontrol -o show job "$aid" | grep -o 'JobState=[A-Z_]*' | sort | uniq -c | xargs)
mstate=$(scontrol -o show job "$mid" | grep -o 'JobState=[A-Z_]*')
log "array job $aid: $states; merge job $mid: $mstate; $((t1 - t0)) s"
for f in "$WORK"/log/dart-vln-*.out; do sed "s|^|  $(basename "$f"): |" "$f" | grep -v '^\s*$' | tail -2; done
[[ $mstate == JobState=COMPLETED ]] || { log "the merge job did not complete"; exit 1; }

# --- the same run in one process -----------------------------------------------------------
t2=$(date +%s)
# shellcheck disable=SC2086
"$DART_VLN" --quiet compare --task "$TASK" --split "$SPLIT" $COMPARE_FLAGS --out "$WORK/single" > /dev/null
t3=$(date +%s)
log "single process: $((t3 - t2)) s"
python3 "$REPO/scripts/slurm/same_results.py" "$RESULTS/merged" "$WORK/single"
log "results in $RESULTS/merged (scratch: $WORK)"
