#!/usr/bin/env bash
# Throwaway single-node Slurm cluster (munged + slurmctld + slurmd) living
# entirely under DIR, for tests.  Needs root, Debian's slurm-wlm and munge.
#
#   scripts/slurm-local.sh start DIR   # prints: export SLURM_CONF=DIR/etc/slurm.conf
#   scripts/slurm-local.sh stop  DIR   # idempotent
#
# Ports: SLURM_LOCAL_PORT_BASE (default 16817) for slurmctld, +1 for slurmd.
# SLURM_LOCAL_EXTRA_CONF: extra slurm.conf lines, e.g. "MinJobAge=4" (makes
# `sbatch --wait` poll every 2 s instead of 2 s then 8 s, 32 s...).
# Nothing under /etc/slurm, /run/munge or the default ports is used.
set -euo pipefail

usage() { echo "usage: $0 start|stop DIR" >&2; exit 2; }
[[ $# -eq 2 ]] || usage
cmd=$1
case $cmd in
  start) mkdir -p "$2" ;;
  stop) [[ -d $2 ]] || exit 0 ;;  # nothing was ever started there
  *) usage ;;
esac
dir=$(cd "$2" && pwd)  # absolute: the paths go into slurm.conf

# Stop the daemons named by our pid files: TERM all, wait up to 10 s, then KILL.
do_stop() {
  local pf pids=() i
  for pf in "$dir/state/slurmd.pid" "$dir/state/slurmctld.pid" "$dir/munge/munged.pid"; do
    # Only a live daemon of ours, not a recycled pid.
    if [[ -s $pf && $(cat "/proc/$(<"$pf")/comm" 2>/dev/null) =~ ^(munged|slurmctld|slurmd)$ ]]; then
      pids+=("$(<"$pf")")
    fi
    rm -f "$pf"
  done
  [[ ${#pids[@]} -gt 0 ]] || return 0
  kill "${pids[@]}" 2>/dev/null || true
  for ((i = 0; i < 100; i++)); do
    kill -0 "${pids[@]}" 2>/dev/null || break  # true while any is alive
    sleep 0.1
  done
  kill -9 "${pids[@]}" 2>/dev/null || true
}

fail() {
  echo "slurm-local: $*" >&2
  for f in "$dir"/log/*.log; do
    [[ -f $f ]] && { echo "==> $f <==" >&2; tail -n 30 "$f" >&2; }
  done
  do_stop
  exit 1
}

do_start() {
  local host port_base mem_mb conf i state
  host=$(hostname -s)
  port_base=${SLURM_LOCAL_PORT_BASE:-16817}
  # RealMemory a bit (10%) below the currently available memory, in MB.
  mem_mb=$(awk '/^MemAvailable:/ { printf "%d", $2 / 1024 * 0.9 }' /proc/meminfo)
  conf=$dir/etc/slurm.conf

  do_stop  # leftovers from an earlier run in the same DIR
  # A busy port would mean talking to someone else's cluster: refuse early.
  for i in "$port_base" "$((port_base + 1))"; do
    if (: >"/dev/tcp/127.0.0.1/$i") 2>/dev/null; then
      echo "slurm-local: port $i in use; set SLURM_LOCAL_PORT_BASE" >&2
      exit 1
    fi
  done
  mkdir -p "$dir"/{etc,spool,state,log,munge}
  chmod 0755 "$dir/munge"  # clients need x on the socket dir

  # munged: private key, socket, pid, seed and log, all under DIR/munge.
  if [[ ! -s $dir/munge/munge.key ]]; then
    dd if=/dev/urandom of="$dir/munge/munge.key" bs=1024 count=1 status=none
  fi
  chmod 0400 "$dir/munge/munge.key"
  munged --force \
    --key-file="$dir/munge/munge.key" \
    --socket="$dir/munge/munge.socket.2" \
    --pid-file="$dir/munge/munged.pid" \
    --seed-file="$dir/munge/munged.seed" \
    --log-file="$dir/log/munged.log" || fail "munged did not start"

  cat >"$conf" <<EOF
ClusterName=skyfixtest
SlurmctldHost=$host
SlurmUser=root
SlurmdUser=root
SlurmctldPort=$port_base
SlurmdPort=$((port_base + 1))
# Slurm 22.05 takes the munge socket from AuthInfo (used by cred/munge too).
AuthType=auth/munge
AuthInfo=socket=$dir/munge/munge.socket.2
CredType=cred/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
MpiDefault=none
MailProg=/bin/true  # else slurmctld logs "Configured MailProg is invalid"
ReturnToService=2
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/state/slurmctld.pid
SlurmdPidFile=$dir/state/slurmd.pid
SlurmctldLogFile=$dir/log/slurmctld.log
SlurmdLogFile=$dir/log/slurmd.log
NodeName=$host CPUs=$(nproc) RealMemory=$mem_mb State=UNKNOWN
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP
${SLURM_LOCAL_EXTRA_CONF:-}
EOF
  export SLURM_CONF=$conf

  # -i: ignore saved state from an earlier run in the same DIR.
  slurmctld -i -f "$conf" || fail "slurmctld did not start"
  slurmd -f "$conf" || fail "slurmd did not start"

  for ((i = 0; i < 60; i++)); do
    state=$(sinfo -h -o %T 2>/dev/null || true)
    [[ $state == idle ]] && { echo "export SLURM_CONF=$conf"; return 0; }
    sleep 0.5
  done
  fail "node not idle after 30 s (sinfo: '${state:-}')"
}

if [[ $cmd == start ]]; then do_start; else do_stop; fi
