#!/usr/bin/env bash
# A single-node Slurm cluster on loopback, for trying anyd's sharded job on a real scheduler:
#
#   eval "$(scripts/slurm.sh start DIR)"   # starts munged, slurmctld and slurmd; prints `export SLURM_CONF=…`
#   sbatch --array=0-3 deploy/slurm/pseudolabel.sbatch …
#   scripts/slurm.sh stop DIR              # stops the three daemons by the PIDs recorded in DIR
#   scripts/slurm.sh restart-slurmd DIR    # stops and starts slurmd alone (the tests' fault)
#
# Everything lives in DIR: the configuration, the daemons' state, logs and PID files, and a munge
# key and socket of its own, so it neither needs nor touches a system-wide Slurm or munge. The
# daemons run as root (SlurmUser=root), as a session on this project's machines is root. Debian's
# slurm-wlm and munge packages are installed by `scripts/setup.sh --test`.
#
# Settings that Debian's Slurm 22.05 needs in a container without systemd or writable cgroups:
# processes tracked by their parent PID (proctrack/linuxproc), no task plugin, cgroup/v1 named in
# cgroup.conf (`disabled` is not a plugin in 22.05). CPUs are the consumable resource
# (select/cons_tres, CR_CPU), so an array runs as many tasks at once as the machine has cores.
set -euo pipefail

usage() { echo "usage: scripts/slurm.sh start|stop|restart-slurmd DIR" >&2; exit 2; }
[ $# = 2 ] || usage
cmd=$1
mkdir -p "$2"
dir=$(cd "$2" && pwd)
node=anyd-node

log() { echo "slurm.sh: $*" >&2; }

# Port numbers from the directory's path, so two clusters (two checkouts' tests) do not collide.
port_base=$((20000 + $(printf '%s' "$dir" | cksum | cut -d' ' -f1) % 20000))

write_config() {
  local cpus mem
  cpus=$(nproc)
  mem=$(($(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 - 1024))
  mkdir -p "$dir/state" "$dir/spool" "$dir/log" "$dir/munge"
  cat > "$dir/slurm.conf" <<EOF
ClusterName=anyd
SlurmctldHost=$(hostname -s)(127.0.0.1)
SlurmctldPort=$port_base
SlurmdPort=$((port_base + 1))
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket=$dir/munge/munge.socket
CredType=cred/munge
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool/%n
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/log/slurmctld.log
SlurmdLogFile=$dir/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
MpiDefault=none
ReturnToService=2
SlurmdTimeout=60
KillWait=5
MinJobAge=600
# A requeued job may start at once (the default holds it back for two minutes).
SchedulerParameters=nohold_on_prolog_fail
NodeName=$node NodeAddr=127.0.0.1 NodeHostname=$(hostname -s) CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=main Nodes=$node Default=YES MaxTime=INFINITE State=UP
EOF
  echo "CgroupPlugin=cgroup/v1" > "$dir/cgroup.conf"
  if [ ! -f "$dir/munge/munge.key" ]; then
    dd if=/dev/urandom of="$dir/munge/munge.key" bs=1024 count=1 status=none
    chmod 600 "$dir/munge/munge.key"
  fi
}

alive() { [ -f "$1" ] && kill -0 "$(cat "$1")" 2>/dev/null; }

wait_for() { # wait_for SECONDS DESCRIPTION COMMAND...
  local until=$((SECONDS + $1)) what=$2
  shift 2
  until "$@" >/dev/null 2>&1; do
    if [ "$SECONDS" -ge "$until" ]; then
      log "$what did not come up within the wait; its log:"
      tail -n 20 "$dir/log/"* >&2 || true
      exit 1
    fi
    sleep 0.2
  done
}

start_slurmd() {
  # -D in the background rather than slurmd's own daemonising: the PID file is ours at once.
  SLURM_CONF="$dir/slurm.conf" slurmd -D -N "$node" -f "$dir/slurm.conf" >>"$dir/log/slurmd.out" 2>&1 &
  echo $! > "$dir/slurmd.pid.ours"
  wait_for 30 slurmd sh -c "SLURM_CONF='$dir/slurm.conf' sinfo -h -N -o '%T' | grep -Eq '^(idle|mixed|allocated)'"
}

stop_pid() { # stop_pid FILE NAME: SIGTERM, then SIGKILL after 10 s
  local f=$1 name=$2 pid
  [ -f "$f" ] || return 0
  pid=$(cat "$f")
  if kill -0 "$pid" 2>/dev/null; then
    kill "$pid" 2>/dev/null || true
    for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.2; done
    if kill -0 "$pid" 2>/dev/null; then log "$name ($pid) did not stop: SIGKILL"; kill -9 "$pid" 2>/dev/null || true; fi
  fi
  rm -f "$f"
}

case "$cmd" in
  start)
    for p in munged slurmctld slurmd; do
      command -v "$p" >/dev/null || { log "$p not found: install Debian's slurm-wlm and munge (scripts/setup.sh --test)"; exit 1; }
    done
    if alive "$dir/slurmctld.pid.ours"; then log "a cluster is already running in $dir"; exit 1; fi
    write_config
    munged --force --key-file "$dir/munge/munge.key" --socket "$dir/munge/munge.socket" \
      --pid-file "$dir/munged.pid.ours" --log-file "$dir/log/munged.log" --seed-file "$dir/munge/munge.seed"
    wait_for 10 munged test -S "$dir/munge/munge.socket"
    SLURM_CONF="$dir/slurm.conf" slurmctld -D -i -f "$dir/slurm.conf" >>"$dir/log/slurmctld.out" 2>&1 &
    echo $! > "$dir/slurmctld.pid.ours"
    wait_for 30 slurmctld env SLURM_CONF="$dir/slurm.conf" scontrol ping
    start_slurmd
    log "cluster up in $dir (slurmctld on 127.0.0.1:$port_base, one node of $(nproc) CPUs)"
    echo "export SLURM_CONF=$dir/slurm.conf"
    ;;
  restart-slurmd)
    stop_pid "$dir/slurmd.pid.ours" slurmd
    start_slurmd
    ;;
  stop)
    stop_pid "$dir/slurmd.pid.ours" slurmd
    stop_pid "$dir/slurmctld.pid.ours" slurmctld
    stop_pid "$dir/munged.pid.ours" munged
    ;;
  *) usage ;;
esac
