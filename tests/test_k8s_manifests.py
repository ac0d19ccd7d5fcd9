"""deploy/k8s: every manifest validates against the Kubernetes schemas that
kubernetes-validate ships (offline, strict: unknown fields are errors), and the parts
no schema covers are checked here: KEDA's ScaledObject and TriggerAuthentication (CRDs,
not in the core schemas) and the names that tie the manifests to each other and to the
code (the Secret, the Redis Service, the queue-depth key from rayfarm/queue/keys.py)."""

import copy
from pathlib import Path

import pytest

from rayfarm import queue as q
from tests.conftest import REPO

kv = pytest.importorskip("kubernetes_validate")
yaml = pytest.importorskip("yaml")

K8S = REPO / "deploy" / "k8s"
VERSIONS = ("1.29.0", kv.latest_version())  # the oldest cluster these target, and the newest schemas
KEDA_KINDS = {"ScaledObject", "TriggerAuthentication"}
NAMESPACE = "rayfarm"


def _docs(path: Path) -> list:
    return [d for d in yaml.safe_load_all(path.read_text()) if d]


def _manifests() -> dict:
    """(file, kind, name) -> document, for every file but the kustomization."""
    out = {}
    for path in sorted(K8S.glob("*.yaml")):
        if path.name == "kustomization.yaml":
            continue
        for doc in _docs(path):
            out[(path.name, doc["kind"], doc["metadata"]["name"])] = doc
    return out


def _by_kind(kind: str) -> dict:
    return {name: doc for (_, k, name), doc in _manifests().items() if k == kind}


def _pod_specs():
    for kind in ("Deployment", "StatefulSet"):
        for name, doc in _by_kind(kind).items():
            yield name, doc["spec"]["template"]


@pytest.mark.parametrize("version", VERSIONS)
def test_every_core_manifest_validates_strictly(version):
    checked = 0
    for (path, kind, name), doc in _manifests().items():
        if kind in KEDA_KINDS:
            with pytest.raises(kv.SchemaNotFoundError):  # a CRD: checked below instead
                kv.validate(doc, version, strict=True)
            continue
        kv.validate(doc, version, strict=True)
        checked += 1
    assert checked >= 9  # namespace, secret, 2 services + dashboard's, statefulset, 3 deployments, pvc


def test_the_validator_would_catch_a_broken_manifest():
    """Not a validator that accepts anything: a typo'd field and a wrong type both fail."""
    worker = _by_kind("Deployment")["rayfarm-worker"]
    typo = copy.deepcopy(worker)
    typo["spec"]["template"]["spec"]["containers"][0]["resource"] = typo["spec"]["template"]["spec"][
        "containers"][0].pop("resources")
    wrong = copy.deepcopy(worker)
    wrong["spec"]["replicas"] = "two"
    for doc in (typo, wrong):
        with pytest.raises(kv.ValidationError):
            kv.validate(doc, VERSIONS[0], strict=True)


def test_everything_lives_in_the_namespace_and_the_kustomization_lists_it():
    for (path, kind, name), doc in _manifests().items():
        if kind != "Namespace":
            assert doc["metadata"].get("namespace") == NAMESPACE, (path, kind, name)
    kust = _docs(K8S / "kustomization.yaml")[0]
    files = {p.name for p in K8S.glob("*.yaml")} - {"kustomization.yaml", "redis-secret.example.yaml"}
    assert set(kust["resources"]) == files and kust["namespace"] == NAMESPACE


def test_selectors_match_their_pods_and_references_resolve():
    secret = _by_kind("Secret")["rayfarm-redis"]
    services = _by_kind("Service")
    pvcs = set(_by_kind("PersistentVolumeClaim"))
    for kind in ("Deployment", "StatefulSet"):
        for name, doc in _by_kind(kind).items():
            labels = doc["spec"]["template"]["metadata"]["labels"]
            assert doc["spec"]["selector"]["matchLabels"].items() <= labels.items(), name
    pods = [template["metadata"]["labels"] for _, template in _pod_specs()]
    for name, svc in services.items():
        assert any(svc["spec"]["selector"].items() <= labels.items() for labels in pods), name
    assert _by_kind("StatefulSet")["rayfarm-redis"]["spec"]["serviceName"] in services
    for name, template in _pod_specs():
        for volume in template["spec"].get("volumes", []):
            if "persistentVolumeClaim" in volume:
                assert volume["persistentVolumeClaim"]["claimName"] in pvcs, name
        for container in template["spec"]["containers"]:
            env = {e["name"]: e for e in container.get("env", [])}
            ref = env["REDIS_PASSWORD"]["valueFrom"]["secretKeyRef"]
            assert ref["name"] == secret["metadata"]["name"] and ref["key"] in secret["stringData"], name
            if name != "rayfarm-redis":  # the farm's parts reach Redis by its Service, the password from env
                names = list(env)
                assert env["RAYFARM_REDIS"]["value"] == "redis://:$(REDIS_PASSWORD)@rayfarm-redis:6379/0", name
                assert names.index("REDIS_PASSWORD") < names.index("RAYFARM_REDIS"), name  # $(...) needs order
                assert not any("RAYFARM_REDIS" in a or "redis://" in a for a in container.get("args", [])), name


def test_workers_request_resources_and_have_time_to_finish_a_tile():
    [worker] = _by_kind("Deployment")["rayfarm-worker"]["spec"]["template"]["spec"]["containers"]
    requests = worker["resources"]["requests"]
    assert requests["cpu"] and requests["memory"]
    assert _by_kind("Deployment")["rayfarm-worker"]["spec"]["template"]["spec"]["terminationGracePeriodSeconds"] >= 60


def test_redis_keeps_an_aof_on_a_volume_with_a_password():
    redis_set = _by_kind("StatefulSet")["rayfarm-redis"]
    [container] = redis_set["spec"]["template"]["spec"]["containers"]
    args = container["args"]
    assert args[args.index("--appendonly") + 1] == "yes"
    assert args[args.index("--requirepass") + 1] == "$(REDIS_PASSWORD)"
    assert args[args.index("--maxmemory-policy") + 1] == "noeviction"
    [claim] = redis_set["spec"]["volumeClaimTemplates"]
    [mount] = container["volumeMounts"]
    assert mount["name"] == claim["metadata"]["name"] and mount["mountPath"] == args[args.index("--dir") + 1]


def test_keda_scales_the_workers_on_the_queue_depth_key():
    """The ScaledObject (by hand: KEDA's CRD schema is not in the core schemas)."""
    [scaled] = _by_kind("ScaledObject").values()
    [auth] = _by_kind("TriggerAuthentication").values()
    assert scaled["apiVersion"] == auth["apiVersion"] == "keda.sh/v1alpha1"
    spec = scaled["spec"]
    assert spec["scaleTargetRef"]["name"] in _by_kind("Deployment")
    assert spec["scaleTargetRef"]["name"] == "rayfarm-worker"
    assert 0 <= spec["minReplicaCount"] < spec["maxReplicaCount"]
    [trigger] = spec["triggers"]
    meta = trigger["metadata"]
    assert trigger["type"] == "redis"  # KEDA's Redis Lists scaler: LLEN of listName
    assert meta["listName"] == q.queued_tiles_key()
    assert int(meta["listLength"]) >= 1 and int(meta["activationListLength"]) >= 0
    assert all(isinstance(v, str) for v in meta.values())  # KEDA's metadata is a map of strings
    host, port = meta["address"].split(":")
    assert host.startswith("rayfarm-redis.rayfarm.svc") and port == "6379"
    assert trigger["authenticationRef"]["name"] == auth["metadata"]["name"]
    [target] = auth["spec"]["secretTargetRef"]
    secret = _by_kind("Secret")["rayfarm-redis"]
    assert (target["parameter"], target["name"]) == ("password", secret["metadata"]["name"])
    assert target["key"] in secret["stringData"]


def test_workers_serve_their_metrics_on_the_declared_port():
    """The worker's --metrics-port is the container's `metrics` port and the scrape annotation."""
    deployment = _by_kind("Deployment")["rayfarm-worker"]
    [worker] = deployment["spec"]["template"]["spec"]["containers"]
    args = worker["args"]
    port = int(args[args.index("--metrics-port") + 1])
    assert args[args.index("--metrics-host") + 1] == "0.0.0.0"  # reachable from outside the pod
    assert {"name": "metrics", "containerPort": port} in worker["ports"]
    annotations = deployment["spec"]["template"]["metadata"]["annotations"]
    assert annotations["prometheus.io/port"] == str(port)
