"""The pseudo-label job as a real Slurm array (scripts/slurm.sh: a one-node cluster on loopback).

Four tasks over the pool; one is killed mid-run and requeued, one killed and resubmitted by its
index alone (`sbatch --array=3`, where SLURM_ARRAY_TASK_COUNT is 1), and slurmd is stopped and
started again while tasks run. A plain `merge` of the four shards must then equal one unsharded
run byte for byte. Then the faults that end with a message: shards of two jobs in one merge, a
shard directory on a full disk.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from conftest import (
    RUN_FLAGS,
    ROOT,
    anyd_bin,
    assert_same_labels,
    env,
    journaled_chunks,
    run_anyd,
    summary,
)

SBATCH = ROOT / "deploy" / "slurm" / "pseudolabel.sbatch"
SHARDS = 4
# Every wait of the test ends by this many seconds, with what it waited for in the message.
WAIT_S = 180

pytestmark = pytest.mark.skipif(
    shutil.which("slurmctld") is None, reason="Debian's slurm-wlm is not installed (scripts/setup.sh --test installs it)"
)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    d = tmp_path_factory.mktemp("slurm")
    p = subprocess.run(["bash", str(ROOT / "scripts" / "slurm.sh"), "start", str(d)], capture_output=True, text=True)
    try:
        assert p.returncode == 0, p.stderr
        conf = p.stdout.strip().removeprefix("export SLURM_CONF=")
        assert Path(conf).is_file(), p.stdout
        e = env()
        e["SLURM_CONF"] = conf
        e["ANYD"] = str(anyd_bin())
        yield {"dir": d, "env": e}
    finally:
        subprocess.run(["bash", str(ROOT / "scripts" / "slurm.sh"), "stop", str(d)], check=False)
        for daemon in ("munged", "slurmctld", "slurmd"):
            assert not (d / f"{daemon}.pid.ours").exists(), f"{daemon} was not stopped"


def slurm(cluster, *cmd: str) -> str:
    p = subprocess.run(list(cmd), env=cluster["env"], capture_output=True, text=True, cwd=cluster["dir"])
    assert p.returncode == 0, f"{' '.join(cmd)}: {p.stderr}"
    return p.stdout.strip()


def state(cluster, task: str) -> str:
    """A task's JobState (`J_I`), from slurmctld (records are kept for MinJobAge after the end)."""
    out = slurm(cluster, "scontrol", "show", "job", "-o", task)
    return next(f.split("=", 1)[1] for f in out.split() if f.startswith("JobState="))


def wait(what: str, cond, timeout: float = WAIT_S, every: float = 0.05):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        got = cond()
        if got:
            return got
        time.sleep(every)
    raise AssertionError(f"waited {timeout} s for {what}")


def submit(cluster, array: str, pool: Path, out: Path) -> str:
    # One CPU a task: two tasks at once on a 2-core machine.
    return slurm(
        cluster, "sbatch", "--parsable", f"--array={array}", "--cpus-per-task=1",
        f"--output={cluster['dir']}/task-%A_%a.log", str(SBATCH), str(pool), str(out), *RUN_FLAGS,
    ).split(";")[0]


def kill_mid_run(cluster, task: str, shard_dir: Path) -> int:
    """SIGKILLs a task once its shard has journaled a chunk and before it finished; returns the
    chunks it had journaled."""
    def running_with_a_chunk():
        s = state(cluster, task)
        if s in ("COMPLETED", "FAILED", "CANCELLED", "TIMEOUT", "NODE_FAIL"):
            log = next(cluster["dir"].glob(f"task-{task}.log"), None)
            raise AssertionError(f"{task} ended ({s}) before it could be killed: {log.read_text()[-2000:] if log else ''}")
        return s == "RUNNING" and journaled_chunks(shard_dir) >= 1

    wait(f"{task} to journal a chunk", running_with_a_chunk, every=0.01)
    slurm(cluster, "scancel", "--signal=KILL", task)
    wait(f"{task} to end", lambda: state(cluster, task) not in ("RUNNING", "COMPLETING"))
    assert not (shard_dir / "summary.json").exists(), f"{task} finished before it was killed"
    return journaled_chunks(shard_dir)


def test_array_killed_requeued_resubmitted_merges_to_one_run(cluster, pool, reference, tmp_path):
    out = tmp_path / "array"
    job = submit(cluster, f"0-{SHARDS - 1}", pool[0], out)

    # Task 1: killed mid-run, then requeued (started at once rather than after Slurm's delay).
    done_before_kill = kill_mid_run(cluster, f"{job}_1", out / "shard-1")
    slurm(cluster, "scontrol", "requeue", f"{job}_1")
    slurm(cluster, "scontrol", "update", f"JobId={job}_1", "StartTime=now")

    # slurmd stopped and started again while tasks run: their processes carry on, and slurmd
    # picks them up again.
    wait("a task running", lambda: "RUNNING" in slurm(cluster, "squeue", "-h", "-j", job, "-o", "%T"))
    subprocess.run(["bash", str(ROOT / "scripts" / "slurm.sh"), "restart-slurmd", str(cluster["dir"])], check=True)

    # Task 3: killed mid-run, then resubmitted by its index alone.
    kill_mid_run(cluster, f"{job}_3", out / "shard-3")
    again = submit(cluster, "3", pool[0], out)

    wait("every task to finish", lambda: not slurm(cluster, "squeue", "-h", "-o", "%i"), every=0.5)
    for task in (f"{job}_0", f"{job}_1", f"{job}_2", f"{again}_3"):
        assert state(cluster, task) == "COMPLETED", (task, (cluster["dir"] / f"task-{task}.log").read_text()[-2000:])
    assert state(cluster, f"{job}_3") == "CANCELLED"

    # The killed shards resumed: their finished chunks were not labelled again.
    assert summary(out / "shard-1")["throughput"]["resumed_chunks"] == done_before_kill > 0
    s3 = summary(out / "shard-3")
    assert s3["throughput"]["resumed_chunks"] > 0 and s3["shards"] == ["3/4"]
    log3 = (cluster["dir"] / f"task-{again}_3.log").read_text()
    assert "resuming shard 3/4 as recorded in the run directory" in log3, log3[-2000:]

    # A plain merge (no filter flag) equals one run, byte for byte.
    merged = tmp_path / "merged"
    p = run_anyd("pseudolabel", "merge", "--out", str(merged), *[str(out / f"shard-{i}") for i in range(SHARDS)])
    assert_same_labels(merged, reference)
    m, r = summary(merged), summary(reference)
    assert (m["frames"], m["kept"], m["rejected"], m["failed"], m["threshold"]) == (
        r["frames"], r["kept"], r["rejected"], r["failed"], r["threshold"]
    ), p.stderr

    # Shards of two jobs in one merge: refused, naming the stranger, and nothing is written.
    other = tmp_path / "other-job"
    run_anyd("pseudolabel", "run", "--manifest", str(pool[0]), "--out", str(other / "shard-0"), "--shard", "0/4",
             "--default-speed", "9.5", "--progress", "quiet", *RUN_FLAGS)
    mixed = tmp_path / "mixed"
    p = run_anyd("pseudolabel", "merge", "--out", str(mixed), str(other / "shard-0"),
                 *[str(out / f"shard-{i}") for i in range(1, SHARDS)], check=False)
    assert p.returncode == 2, p.stderr
    assert f"{out / 'shard-1'} is from another job than {other / 'shard-0'}" in p.stderr, p.stderr
    assert "default_speed" in p.stderr, p.stderr
    assert not (mixed / "labels.jsonl").exists()


@pytest.fixture
def small_disk(tmp_path):
    """A 1 MiB tmpfs: a shard's outputs do not fit."""
    mnt = tmp_path / "small-disk"
    mnt.mkdir()
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "anyd-full-disk", str(mnt)], capture_output=True, text=True)
    if p.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {p.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", str(mnt)], check=True)


def test_shard_on_a_full_disk_fails_clearly_and_resumes(pool, tmp_path, small_disk):
    shard = small_disk / "shard-0"
    args = ["pseudolabel", "run", "--manifest", str(pool[0]), "--out", str(shard), "--shard", "0/4", "--progress", "quiet", *RUN_FLAGS]
    p = run_anyd(*args, check=False)
    assert p.returncode == 2, p.stderr
    assert "No space left on device" in p.stderr and str(small_disk) in p.stderr, p.stderr
    journaled = journaled_chunks(shard)
    assert journaled >= 1, "nothing was journaled before the disk filled"
    # Room again: the run resumes from its journal and finishes with the same labels as shard 0
    # of an untroubled run.
    subprocess.run(["mount", "-o", "remount,size=64m", str(small_disk)], check=True)
    run_anyd(*args)
    assert summary(shard)["throughput"]["resumed_chunks"] >= 1
    untroubled = tmp_path / "shard-0"
    run_anyd(*(a if a != str(shard) else str(untroubled) for a in args))
    assert_same_labels(shard, untroubled)
    assert summary(shard)["frames"] == summary(untroubled)["frames"] > 0
