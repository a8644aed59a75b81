"""The Kubernetes manifests in deploy/k8s: valid against the Kubernetes schemas (offline, with
kubernetes-validate), holding what a cluster operator relies on, and the Indexed Job's own command
line, run for every index with the environment the Job gives each pod, merging to one run."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import kubernetes_validate
import pytest
import yaml

from conftest import ROOT, assert_same_labels, run_anyd, summary, write_pool

K8S = ROOT / "deploy" / "k8s"
MANIFESTS = sorted(K8S.glob("*.yaml"))
# The oldest Kubernetes the manifests are for (backoffLimitPerIndex is beta there) and the newest
# schema kubernetes-validate ships.
VERSIONS = ("1.29.0", "1.37.0")


def docs(path: Path) -> list[dict]:
    return [d for d in yaml.safe_load_all(path.read_text()) if d]


def one(kind: str) -> dict:
    found = [d for p in MANIFESTS for d in docs(p) if d["kind"] == kind]
    assert len(found) == 1, f"expected one {kind} in {K8S}, found {len(found)}"
    return found[0]


def test_the_manifests_are_there():
    assert {p.name for p in MANIFESTS} >= {"pseudolabel-job.yaml", "serve.yaml"}


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("path", MANIFESTS, ids=lambda p: p.name)
def test_manifest_validates_against_the_kubernetes_schema(path, version):
    for d in docs(path):
        # strict: an unknown field (a typo) is an error, not silently dropped by the API server.
        kubernetes_validate.validate(d, version, strict=True)


def test_a_broken_manifest_is_caught():
    job = one("Job")
    job["spec"]["template"]["spec"]["containers"][0]["readinessProbee"] = {}
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(job, VERSIONS[-1], strict=True)


def test_images_are_named_by_digest():
    for p in MANIFESTS:
        for d in docs(p):
            spec = d.get("spec", {}).get("template", {}).get("spec")
            for c in (spec or {}).get("containers", []):
                assert re.fullmatch(r"[^@:]+(:\d+)?/anyd@sha256:[0-9a-f]{64}", c["image"]), (p.name, c["image"])


def test_serve_deployment_probes_resources_and_shutdown():
    dep = one("Deployment")
    pod = dep["spec"]["template"]["spec"]
    (c,) = pod["containers"]
    assert c["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert c["livenessProbe"]["httpGet"]["path"] == "/healthz"
    assert {"cpu", "memory"} <= set(c["resources"]["requests"])
    # Graceful shutdown: the longest request anyd lets run ends inside the grace period.
    timeout = next(float(a.split("=", 1)[1]) for a in c["args"] if a.startswith("--request-timeout-s="))
    assert timeout < pod["terminationGracePeriodSeconds"]
    port = next(a.split(":")[-1] for a in c["args"] if a.startswith("--listen="))
    assert int(port) == c["ports"][0]["containerPort"]
    svc = one("Service")
    assert svc["spec"]["selector"] == dep["spec"]["selector"]["matchLabels"]


def expand(arg: str, env: dict[str, str]) -> str:
    """Kubernetes' $(VAR) expansion of container args."""
    return re.sub(r"\$\((\w+)\)", lambda m: env[m.group(1)], arg)


def test_indexed_job_command_line_for_every_index_merges_to_one_run(tmp_path):
    job = one("Job")
    spec = job["spec"]
    assert spec["completionMode"] == "Indexed"
    (c,) = spec["template"]["spec"]["containers"]
    completions = spec["completions"]
    env = {e["name"]: e["value"] for e in c["env"]}
    assert env["JOB_COMPLETIONS"] == str(completions)
    assert {"cpu", "memory"} <= set(c["resources"]["requests"])
    # The pod's volumes, here as directories: the frame pool under /data, the shards under /out.
    mounts = {m["mountPath"]: tmp_path / m["name"] for m in c["volumeMounts"]}
    for d in mounts.values():
        d.mkdir()
    manifest_arg = next(a for a in c["args"] if a.startswith("--manifest="))
    pool = Path(manifest_arg.split("=", 1)[1])
    host_pool = mounts["/data"] / pool.relative_to("/data")
    host_pool.parent.mkdir(parents=True)
    frames = write_pool(host_pool, repeats=2)

    def on_host(arg: str) -> str:
        flag, eq, value = arg.partition("=")
        for mount, d in mounts.items():
            if eq and value.startswith(f"{mount}/"):
                return f"{flag}={d}{value[len(mount):]}"
        return arg

    for index in range(completions):
        pod_env = {**env, "JOB_COMPLETION_INDEX": str(index)}
        args = [on_host(expand(a, pod_env)) for a in c["args"]]
        run_anyd(*args, extra_env=pod_env)
    shards = sorted(mounts["/out"].glob("shard-*"))
    assert [s.name for s in shards] == sorted(f"shard-{i}" for i in range(completions))
    merged = tmp_path / "merged"
    run_anyd("pseudolabel", "merge", "--out", str(merged), *map(str, shards))
    # One run of the same command line without the Job's environment.
    one_run = tmp_path / "one-run"
    args = [on_host(a) for a in c["args"] if not a.startswith("--out=")]
    run_anyd(*args, f"--out={one_run}")
    assert_same_labels(merged, one_run)
    assert summary(merged)["frames"] == frames
    assert summary(one_run)["shards"] == ["0/1"]
    shutil.rmtree(tmp_path / "out")
