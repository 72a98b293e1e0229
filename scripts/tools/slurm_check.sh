#!/usr/bin/env bash
# Runs the job-array runbook of docs/distributed.md on a real Slurm, on this machine:
# installs Slurm and munge from Debian's packages (when missing), starts a one-node
# controller and daemon on localhost, submits the runbook's array (4 tasks) over a
# synthetic KITTI 2015 folder, requeues one task while it runs (`scontrol requeue`, which
# kills it and starts it again: --skip-existing resumes it), merges the parts, and checks
# that the merge equals the unsharded eval field for field and that no temporary file is
# left. Needs root (the daemons run as root); not part of CI.
#
#   scripts/tools/slurm_check.sh            # uses target/debug/stereoflow (cargo build)
#   STEREOFLOW=target/release/stereoflow FRAMES=16 scripts/tools/slurm_check.sh
set -euo pipefail

ROOT=$(cd "$(dirname "$0")/../.." && pwd)
BIN=$(realpath "${STEREOFLOW:-$ROOT/target/debug/stereoflow}")
FRAMES=${FRAMES:-12}
TASKS=4
WORK=$(mktemp -d /tmp/slurm-check.XXXXXX)
echo "work folder: $WORK"

if ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; then
    apt-get install -y -qq slurm-wlm munge >/dev/null
fi
[ -x "$BIN" ] || (cd "$ROOT" && cargo build --quiet --bin stereoflow)
(cd "$ROOT" && cargo build --quiet --example synth_kitti)
SYNTH=$ROOT/target/debug/examples/synth_kitti

# --- munge and a one-node Slurm on localhost ---
mkdir -p /etc/munge /var/log/munge /var/lib/munge /run/munge
[ -s /etc/munge/munge.key ] || dd if=/dev/urandom of=/etc/munge/munge.key bs=1024 count=1 status=none
chmod 400 /etc/munge/munge.key
pgrep -x munged >/dev/null || munged --force
NODE=$(hostname -s)
CPUS=$(nproc)
mkdir -p "$WORK/spool/ctld" "$WORK/spool/d"
cat > "$WORK/slurm.conf" <<EOF
ClusterName=check
SlurmctldHost=$NODE(127.0.0.1)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
JobRequeue=1
StateSaveLocation=$WORK/spool/ctld
SlurmdSpoolDir=$WORK/spool/d
SlurmctldPidFile=$WORK/slurmctld.pid
SlurmdPidFile=$WORK/slurmd.pid
SlurmctldLogFile=$WORK/slurmctld.log
SlurmdLogFile=$WORK/slurmd.log
NodeName=$NODE NodeAddr=127.0.0.1 CPUs=$CPUS State=UNKNOWN
PartitionName=check Nodes=ALL Default=YES MaxTime=INFINITE State=UP
EOF
export SLURM_CONF=$WORK/slurm.conf
cleanup() {
    scancel --quiet --user root 2>/dev/null || true
    [ -f "$WORK/slurmd.pid" ] && kill "$(cat "$WORK/slurmd.pid")" 2>/dev/null || true
    [ -f "$WORK/slurmctld.pid" ] && kill "$(cat "$WORK/slurmctld.pid")" 2>/dev/null || true
}
trap cleanup EXIT
slurmctld -c -f "$SLURM_CONF"
slurmd -f "$SLURM_CONF"
for _ in $(seq 60); do
    sinfo -h -o %T 2>/dev/null | grep -qE '^(idle|mixed|allocated)' && break
    sleep 1
done
sinfo

# --- a synthetic benchmark and the runbook's array ---
"$SYNTH" "$WORK/data" "$FRAMES" >/dev/null
rm -rf "$WORK/data/pred"   # the array makes its own predictions
DATA=$WORK/data/kitti
mkdir -p "$WORK/shared/pred" "$WORK/shared/parts" "$WORK/logs"
cat > "$WORK/job.sh" <<EOF
#!/usr/bin/env bash
set -euo pipefail
N=$TASKS K=\$SLURM_ARRAY_TASK_ID
"$BIN" --threads 1 infer --dataset kitti2015 --root "$DATA" -o "$WORK/shared/pred" --shard \$K/\$N --skip-existing
"$BIN" eval --dataset kitti2015 --root "$DATA" --pred-dir "$WORK/shared/pred" --shard \$K/\$N --json "$WORK/shared/parts/part\$K.json"
EOF
chmod +x "$WORK/job.sh"
JOB=$(sbatch --parsable --requeue --open-mode=append --array=0-$((TASKS - 1)) --cpus-per-task=1 \
    --output="$WORK/logs/%A_%a.out" "$WORK/job.sh")
echo "submitted array job $JOB ($TASKS tasks over $FRAMES frames)"

# Requeue task 1 once it has written its first pair's outputs (listing position 1: PFM and
# EXR, the default formats) and not its last pair's (position 1 + 4 * (its count - 1)):
# killed mid-run, it must resume and write only the pairs it lacks.
VICTIM=1
PRED=$WORK/shared/pred/training/image_2
first=$(printf '%06d_10' "$VICTIM")
last=$(printf '%06d_10' $((VICTIM + TASKS * ((FRAMES - 1 - VICTIM) / TASKS))))
for _ in $(seq 1200); do
    state=$(squeue -h -j "${JOB}_$VICTIM" -o %T 2>/dev/null || true)
    if [ "$state" = RUNNING ] && [ -f "$PRED/$first.pfm" ] && [ -f "$PRED/$first.exr" ] && [ ! -f "$PRED/$last.pfm" ]; then break; fi
    sleep 0.1
done
echo "requeueing ${JOB}_$VICTIM (state $state; it has written $first, not $last)"
scontrol requeue "${JOB}_$VICTIM"
for _ in $(seq 1800); do
    [ -z "$(squeue -h -j "$JOB" 2>/dev/null)" ] && break
    sleep 1
done
[ -z "$(squeue -h -j "$JOB")" ] || { echo "FAIL: the array did not finish"; exit 1; }
restarts=$(scontrol show job "${JOB}_$VICTIM" 2>/dev/null | grep -o 'Restarts=[0-9]*' || echo "Restarts=?")
echo "task $VICTIM: $restarts"
for log in "$WORK"/logs/*.out; do echo "--- $(basename "$log")"; cat "$log"; done

# --- merge, compare with the unsharded run, look for temporaries ---
"$BIN" eval --merge "$WORK"/shared/parts/part*.json --json "$WORK/merged.json" >/dev/null
"$BIN" eval --dataset kitti2015 --root "$DATA" --pred-dir "$WORK/shared/pred" --json "$WORK/whole.json" >/dev/null
python3 - "$WORK/merged.json" "$WORK/whole.json" <<'EOF'
import json, sys
merged, whole = (json.load(open(p)) for p in sys.argv[1:3])
bad = [k for k in whole if merged.get(k) != whole[k]]
print(f"fields compared: {len(whole)}; differing: {bad or 'none'}; count {whole['count']}")
sys.exit(1 if bad or merged != whole else 0)
EOF
temps=$(find "$WORK/shared" -name '.*.tmp' | wc -l)
echo "temporary files left: $temps"
[ "$temps" -eq 0 ]
preds=$(find "$WORK/shared/pred" -name '*.pfm' | wc -l)
[ "$preds" -eq "$FRAMES" ] || { echo "FAIL: $preds predictions for $FRAMES frames"; exit 1; }
echo "PASS: merge of $TASKS parts equals the unsharded eval; $preds predictions; no temporaries"
