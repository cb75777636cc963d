"""The cluster path: sweeps/cluster.yaml through Ray's own validation, sweeps/submit.py's
defaults, and a real two-node Ray cluster on this machine running jobs submitted through Ray Jobs.

The two-node cluster is private to the test: its own ports, temp dirs and auth token, every Ray
process in a session started by the test, and only those processes are stopped at the end (never
`ray stop`, which would stop every Ray on the machine).
"""

from __future__ import annotations

import contextlib
import copy
import json
import os
import random
import secrets
import shlex
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jsonschema
import pytest
import yaml

from didrive.sweeps.submit import cluster_argv

REPO = Path(__file__).resolve().parents[1]
CLUSTER_YAML = REPO / "sweeps" / "cluster.yaml"
BIN = Path(sys.executable).parent
"""The venv's bin folder: `ray` and `didrive` (the editable install points at this checkout)."""

START_TIMEOUT_S = 90
JOB_TIMEOUT_S = 240
STOP_GRACE_S = 3


# -- sweeps/cluster.yaml -------------------------------------------------------------------------


def _load_cluster_yaml() -> dict[str, Any]:
    return yaml.safe_load(CLUSTER_YAML.read_text())


def _ray_validate(config: dict[str, Any]) -> dict[str, Any]:
    """What `ray up` does before it talks to the cloud: fill in the provider's defaults, merge the
    setup commands, then Ray's schema and consistency checks."""
    from ray.autoscaler._private.util import prepare_config, validate_config

    prepared = prepare_config(copy.deepcopy(config))
    validate_config(prepared)
    return prepared


def test_cluster_yaml_passes_ray_validation_and_binds_to_loopback() -> None:
    config = _load_cluster_yaml()
    prepared = _ray_validate(config)

    types = prepared["available_node_types"]
    head = types[prepared["head_node_type"]]
    assert head["resources"]["CPU"] == 0  # the head runs drivers and MLflow, not trials
    workers = [t for name, t in types.items() if name != prepared["head_node_type"]]
    assert workers and all(t["resources"]["CPU"] > 0 for t in workers)
    assert any("worker_node" in t["resources"] for t in workers)
    assert prepared["max_workers"] >= max(t.get("min_workers", 0) for t in workers)
    # a GPU worker type: the CUDA build of the pinned torch, and the MLflow tunnel of every
    # worker (its own worker_setup_commands replace the global ones)
    (gpu,) = [t for t in workers if t["resources"].get("GPU")]
    gpu_setup = " ".join(gpu["worker_setup_commands"])
    assert "pip install -q torch==2.13.0" in gpu_setup and "cuda.is_available()" in gpu_setup
    assert "-L 127.0.0.1:5000:127.0.0.1:5000 ubuntu@$RAY_HEAD_IP" in gpu_setup
    assert gpu["docker"]["worker_image"].endswith("-gpu")

    setup = " ".join(prepared["setup_commands"])
    assert "torch==2.13.0" in setup and "didrive" in setup
    assert "DIDRIVE_STORAGE=/mnt/didrive" in setup  # shared storage = Tune's storage_path
    assert all(mount.startswith("~") or mount.startswith("/") for mount in prepared["file_mounts"])

    head_setup = " ".join(prepared["head_setup_commands"])
    assert "mlflow server --host 127.0.0.1" in head_setup
    assert "--artifacts-destination /mnt/didrive/" in head_setup
    # Every node logs to http://127.0.0.1:5000: the head's server, or on a worker an SSH tunnel
    # to the head's loopback.
    assert "MLFLOW_TRACKING_URI=http://127.0.0.1:5000" in setup
    worker_setup = " ".join(prepared["worker_setup_commands"])
    assert "-L 127.0.0.1:5000:127.0.0.1:5000 ubuntu@$RAY_HEAD_IP" in worker_setup
    start = " ".join(prepared["head_start_ray_commands"])
    assert "--dashboard-host=127.0.0.1" in start
    # Nothing in the file binds to every interface.
    assert "0.0.0.0" not in CLUSTER_YAML.read_text()


@pytest.mark.parametrize(
    ("breakage", "error", "message"),
    [
        ("no head_node_type", ValueError, "must be one of `available_node_types`"),
        ("head_node_type not a node type", ValueError, "must be one of `available_node_types`"),
        ("node type without resources", jsonschema.ValidationError, "'resources' is a required"),
        ("unknown top-level key", jsonschema.ValidationError, "'storage_path' was unexpected"),
        ("min_workers above max_workers", ValueError, "smaller than the sum of `min_workers`"),
    ],
)
def test_broken_cluster_yaml_is_rejected(
    breakage: str, error: type[Exception], message: str
) -> None:
    config = _load_cluster_yaml()
    _ray_validate(config)  # the unbroken file passes
    if breakage == "no head_node_type":
        # prepare_config then fills in the AWS default, "ray.head.default", which is not ours.
        del config["head_node_type"]
    elif breakage == "head_node_type not a node type":
        config["head_node_type"] = "gpu_head"
    elif breakage == "node type without resources":
        del config["available_node_types"]["cpu_worker"]["resources"]
    elif breakage == "unknown top-level key":
        config["storage_path"] = "s3://bucket/runs"  # Tune's, not the launcher's
    else:
        config["available_node_types"]["cpu_worker"]["min_workers"] = config["max_workers"] + 1
    with pytest.raises(error, match=message):
        _ray_validate(config)


# -- sweeps/submit.py ----------------------------------------------------------------------------


def test_submit_adds_cluster_defaults_only_where_missing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    env = {"DIDRIVE_STORAGE": "/mnt/didrive/runs"}
    assert cluster_argv(["sweep", "sweeps/ablation.yaml", "--size", "smoke"], env)[-4:] == [
        "--address", "auto", "--out", "/mnt/didrive/runs/sweep"]
    given = ["evaluate", "--policy", "expert", "--address=ray://h:10001", "--out", str(tmp_path)]
    assert cluster_argv(given, env) == given
    assert cluster_argv(["report", "--out", "x"], env) == ["report", "--out", "x"]
    assert cluster_argv(["pipeline"], {}) == ["pipeline", "--address", "auto"]
    # One training run across the cluster's nodes joins it; a one-process run trains where it is.
    assert cluster_argv(["train", "--algo", "td3_bc", "--data-parallel", "4"], env)[-4:] == [
        "--address", "auto", "--out", "/mnt/didrive/runs/train"]
    assert "--address" not in cluster_argv(["train", "--algo", "td3_bc"], env)
    # No checkout on the head: the packaged sweep file is used.
    monkeypatch.chdir(tmp_path)
    resolved = cluster_argv(["sweep", "sweeps/ablation.yaml"], {})[1]
    assert resolved != "sweeps/ablation.yaml" and Path(resolved).is_file()
    assert yaml.safe_load(Path(resolved).read_text())["name"] == "ablation"


# -- a real two-node cluster ---------------------------------------------------------------------


PRIVATE_PORTS = range(20_000, 32_768)
"""Where the cluster's ports are drawn from: above Ray's worker ports (10002-19999) and below the
kernel's ephemeral range (32768-60999), from which every outgoing connection and every other
Ray's randomly placed servers take theirs. A port drawn with bind(0) lies in that range and can
be taken by the other test lane in the seconds before `ray start` binds it (stop 38: the GCS
failed with "Address already in use")."""

START_ATTEMPTS = 3
PORT_TAKEN = ("Address already in use", "Failed to start the grpc server")


def _free_ports(count: int, rng: random.Random, taken: set[int]) -> list[int]:
    """Distinct free TCP ports in PRIVATE_PORTS, none in `taken` (which grows by them), each
    checked by binding it."""
    ports: list[int] = []
    while len(ports) < count:
        port = rng.choice(PRIVATE_PORTS)
        if port in taken:
            continue
        with socket.socket() as sock:
            try:
                sock.bind(("127.0.0.1", port))
            except OSError:
                continue
        ports.append(port)
        taken.add(port)
    return ports


def _session_pids(sid: int) -> list[int]:
    """Processes of one session (everything a `ray start` started via start_new_session)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        if int(fields[3]) == sid and fields[0] != "Z":
            pids.append(int(entry.name))
    return pids


def _pids_mentioning(text: str) -> list[int]:
    """Processes whose command line names `text` (our temp dirs), whatever their session."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().decode(errors="replace")
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if text in cmdline and state != "Z":
            pids.append(int(entry.name))
    return pids


def _kill(pids: list[int], sig: int) -> None:
    for pid in pids:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, sig)


@dataclass
class Node:
    process: subprocess.Popen[bytes]
    temp_dir: Path
    log: Path


@dataclass
class LocalCluster:
    """Two Ray nodes on this machine, started and stopped by the test alone."""

    root: Path
    token: str
    env: dict[str, str]
    head_cpus: int = 1
    workers: int = 1
    gcs_port: int = 0
    dashboard_port: int = 0
    nodes: list[Node] = field(default_factory=list)

    @property
    def dashboard(self) -> str:
        return f"http://127.0.0.1:{self.dashboard_port}"

    def start(self) -> None:
        """Start the nodes; a node that fails to bind a port (taken since it was checked) is
        stopped with the rest and the cluster started again on other ports."""
        rng = random.Random(secrets.randbits(32))
        for attempt in range(1, START_ATTEMPTS + 1):
            try:
                self._start_all(rng)
                return
            except RuntimeError as error:
                if attempt == START_ATTEMPTS or not any(text in str(error) for text in PORT_TAKEN):
                    raise
                left = self.remove()
                assert not left, f"Ray processes alive after a failed start: {left}"

    def _start_all(self, rng: random.Random) -> None:
        taken: set[int] = set()
        (self.gcs_port, self.dashboard_port, client_port, *head_ports) = _free_ports(9, rng, taken)
        self._start_node("head", [
            "--head", f"--port={self.gcs_port}", "--dashboard-host=127.0.0.1",
            f"--dashboard-port={self.dashboard_port}", f"--ray-client-server-port={client_port}",
        ], head_ports, self.head_cpus)
        self.wait_for_nodes(1)
        for number in range(self.workers):
            self._start_node("worker", [
                f"--address=127.0.0.1:{self.gcs_port}", '--resources={"worker_node": 1}',
            ], _free_ports(6, rng, taken))
            self.wait_for_nodes(2 + number)

    def node_of(self, pid: int) -> Node:
        """The node whose session holds process `pid` (a worker process runs in its raylet's)."""
        return next(node for node in self.nodes if pid in _session_pids(node.process.pid))

    def _start_node(self, name: str, args: list[str], ports: list[int], cpus: int = 1) -> None:
        # Short paths: Ray's Unix sockets live under the temp dir (108-byte limit).
        temp_dir = Path(tempfile.mkdtemp(prefix=f"drc-{name[0]}-", dir="/tmp"))
        log = self.root / f"ray-{name}.log"
        manager, objects, agent, agent_grpc, runtime_env, metrics = ports
        command = [
            str(BIN / "ray"), "start", "--block", *args, f"--num-cpus={cpus}",
            f"--temp-dir={temp_dir}", "--disable-usage-stats",
            f"--object-store-memory={96 * 1024**2}",
            f"--node-manager-port={manager}", f"--object-manager-port={objects}",
            f"--dashboard-agent-listen-port={agent}", f"--dashboard-agent-grpc-port={agent_grpc}",
            f"--runtime-env-agent-port={runtime_env}", f"--metrics-export-port={metrics}",
        ]
        with log.open("wb") as sink:
            process = subprocess.Popen(command, env=self.env, stdout=sink,
                                       stderr=subprocess.STDOUT, start_new_session=True)
        self.nodes.append(Node(process, temp_dir, log))

    def api(self, path: str) -> Any:
        request = urllib.request.Request(
            self.dashboard + path, headers={"Authorization": f"Bearer {self.token}"})
        with urllib.request.urlopen(request, timeout=10) as response:
            return json.loads(response.read())

    def alive_nodes(self) -> list[dict[str, Any]]:
        rows = self.api("/api/v0/nodes?limit=100&detail=1")["data"]["result"]["result"]
        return [row for row in rows if row["state"] == "ALIVE"]

    def wait_for_nodes(self, count: int) -> None:
        deadline = time.monotonic() + START_TIMEOUT_S
        last: Exception | None = None
        while time.monotonic() < deadline:
            for node in self.nodes:
                if node.process.poll() is not None:
                    raise RuntimeError(f"ray start exited with {node.process.returncode}:\n"
                                       + node.log.read_text()[-3000:])
            try:
                if len(self.alive_nodes()) >= count:
                    return
            except OSError as error:  # the dashboard is not up yet
                last = error
            time.sleep(1)
        raise TimeoutError(f"{count} Ray nodes not alive after {START_TIMEOUT_S} s ({last})")

    def leftovers(self) -> list[int]:
        pids = [pid for node in self.nodes for pid in _session_pids(node.process.pid)]
        pids += [pid for node in self.nodes for pid in _pids_mentioning(str(node.temp_dir))]
        return sorted(set(pids))

    def stop(self) -> list[int]:
        """SIGTERM every process we started (worker node first), SIGKILL what is left after the
        grace period; the pids still alive after that (should be none)."""
        for node in reversed(self.nodes):
            _kill(_session_pids(node.process.pid), signal.SIGTERM)
        deadline = time.monotonic() + STOP_GRACE_S
        while self.leftovers() and time.monotonic() < deadline:
            time.sleep(0.5)
        _kill(self.leftovers(), signal.SIGKILL)
        for node in self.nodes:
            with contextlib.suppress(subprocess.TimeoutExpired):
                node.process.wait(timeout=5)
        time.sleep(0.5)
        return self.leftovers()

    def remove(self) -> list[int]:
        """`stop`, then delete the nodes' temp dirs and forget the nodes; the pids still alive."""
        left = self.stop()
        for node in self.nodes:
            subprocess.run(["rm", "-rf", str(node.temp_dir)], check=False)
        self.nodes.clear()
        return left


@contextlib.contextmanager
def local_cluster(root: Path, head_cpus: int = 1, workers: int = 1) -> Iterator[LocalCluster]:
    """A private cluster on this machine, stopped (every process it started) at the end."""
    # A private token (Ray 2.61 authenticates the dashboard, Jobs API and RPCs with one): the
    # user's ~/.ray/auth_token is neither read nor written.
    token = secrets.token_hex(32)
    token_file = root / "auth_token"
    token_file.write_text(token)
    token_file.chmod(0o600)
    env = {k: v for k, v in os.environ.items()
           if not k.startswith("RAY_") and k != "MLFLOW_TRACKING_URI"}
    env.update(RAY_USAGE_STATS_ENABLED="0", RAY_AUTH_TOKEN_PATH=str(token_file),
               OMP_NUM_THREADS="1", PYGAME_HIDE_SUPPORT_PROMPT="1")
    local = LocalCluster(root, token, env, head_cpus, workers)
    try:
        local.start()
        yield local
    finally:
        left = local.remove()
        assert not left, f"Ray processes still alive after stopping the test cluster: {left}"


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalCluster]:
    """A head and a worker node with one CPU each."""
    with local_cluster(tmp_path_factory.mktemp("cluster")) as local:
        yield local


def _jobs(cluster: LocalCluster) -> Any:
    from ray.job_submission import JobSubmissionClient

    return JobSubmissionClient(cluster.dashboard,
                               headers={"Authorization": f"Bearer {cluster.token}"})


def _submit(cluster: LocalCluster, argv: list[str], working_dir: Path) -> str:
    """Submit `didrive ARGV` through Ray Jobs; its submission id."""
    return str(_jobs(cluster).submit_job(
        entrypoint=shlex.join([str(BIN / "didrive"), *argv]),
        # No env_vars here: init_ray gives the driver's runtime_env OMP_NUM_THREADS and
        # PYGAME_HIDE_SUPPORT_PROMPT, and Ray refuses a job whose runtime_env sets the same keys.
        runtime_env={"working_dir": str(working_dir)},
    ))


def _submit_and_wait(cluster: LocalCluster, argv: list[str], working_dir: Path) -> dict[str, Any]:
    """Submit `didrive ARGV` through Ray Jobs; wait for SUCCEEDED; the job's info."""
    return _wait(cluster, _submit(cluster, argv, working_dir))


def _wait(cluster: LocalCluster, submission: str) -> dict[str, Any]:
    """Wait for a submitted job to succeed; its info and logs."""
    from ray.job_submission import JobStatus

    client = _jobs(cluster)
    deadline = time.monotonic() + JOB_TIMEOUT_S
    status = client.get_job_status(submission)
    while not status.is_terminal() and time.monotonic() < deadline:
        time.sleep(2)
        status = client.get_job_status(submission)
    logs = client.get_job_logs(submission)
    if not status.is_terminal():
        client.stop_job(submission)
    assert status == JobStatus.SUCCEEDED, f"job {submission} is {status}:\n{logs[-4000:]}"
    info = client.get_job_info(submission)
    return {"submission_id": submission, "job_id": info.job_id, "logs": logs}


def _job_dir(tmp_path: Path) -> Path:
    working_dir = tmp_path / "job"
    working_dir.mkdir()
    (working_dir / "README").write_text("working_dir shipped to the job by Ray Jobs\n")
    return working_dir


def test_evaluation_job_spreads_actors_over_both_nodes(
    cluster: LocalCluster, tmp_path: Path
) -> None:
    import polars as pl
    from mlflow import MlflowClient

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    out = tmp_path / "eval"
    job = _submit_and_wait(cluster, [
        "evaluate", "--policy", "expert", "--map", "town03", "--vehicles", "20",
        # Two groups of one episode for two actors: the driver hands one to each at once.
        "--episodes", "2", "--lockstep", "1", "--max-steps", "20", "--workers", "2",
        "--address", "auto",
        "--no-progress", "--out", str(out), "--tracking-uri", uri, "--experiment", "cluster",
    ], _job_dir(tmp_path))

    nodes = {row["node_id"] for row in cluster.alive_nodes()}
    assert len(nodes) == 2
    # The evaluator actors of this job, and the node each lived on.
    actors = cluster.api(f"/api/v0/actors?limit=1000&filter_keys=job_id&filter_predicates=%3D"
                         f"&filter_values={job['job_id']}")["data"]["result"]["result"]
    node_of_pid = {actor["pid"]: actor["node_id"] for actor in actors if actor.get("pid")}
    # The job's only actors are its two evaluators, one per node (a CPU each, a CPU per node).
    assert len(actors) == 2 and {actor["node_id"] for actor in actors} == nodes
    rows = pl.read_parquet(next(out.rglob("*.parquet")))
    assert rows.height == 2
    assert {node_of_pid[pid] for pid in rows["pid"].to_list()} == nodes

    client = MlflowClient(tracking_uri=uri)
    runs = client.search_runs([client.get_experiment_by_name("cluster").experiment_id])
    assert [(r.data.tags["kind"], r.info.status) for r in runs] == [("evaluate", "FINISHED")]


def test_smoke_sweep_runs_trials_on_both_nodes_and_logs_them(
    cluster: LocalCluster, tmp_path: Path
) -> None:
    from mlflow import MlflowClient

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    sweep_file = yaml.safe_load((REPO / "sweeps" / "ablation.yaml").read_text())
    grid = sweep_file["sizes"]["smoke"]["grid"]
    expected_trials = len(grid["row"]) * len(grid["vehicles"]) * len(grid["seed"])
    assert expected_trials >= 2  # one trial per node at least
    job = _submit_and_wait(cluster, [
        "sweep", str(REPO / "sweeps" / "ablation.yaml"), "--size", "smoke", "--address", "auto",
        "--max-concurrent", "2", "--out", str(tmp_path / "sweeps"), "--tracking-uri", uri,
        "--experiment", "cluster-sweep",
    ], _job_dir(tmp_path))
    assert f"{expected_trials}/{expected_trials} trials finished" in job["logs"]

    client = MlflowClient(tracking_uri=uri)
    runs = client.search_runs([client.get_experiment_by_name("cluster-sweep").experiment_id])
    assert all(r.info.status == "FINISHED" for r in runs), [(r.info.run_name, r.info.status)
                                                           for r in runs]
    (parent,) = [r for r in runs if r.data.tags.get("kind") == "sweep"]
    trials = [r for r in runs if "ray_node_id" in r.data.tags]
    assert len(trials) == expected_trials
    assert all(r.data.tags["mlflow.parentRunId"] == parent.info.run_id for r in trials)
    assert sorted(r.data.tags["ablation_row"] for r in trials) == sorted(grid["row"])
    nodes = {row["node_id"] for row in cluster.alive_nodes()}
    assert len(nodes) == 2
    assert {r.data.tags["ray_node_id"] for r in trials} == nodes


LOST_NODE_SWEEP = """\
name: lost
algo: td3_bc
data: {{path: {data}}}
train: {{steps: 3000, log_every: 10, eval_every: 250, checkpoint_every: 250, eval_episodes: 1,
        eval_max_steps: 10}}
overrides: {{td3_bc: {{batch_size: 32}}}}
max_failures: 1
grid: {{seed: [0]}}
"""


def test_a_trial_whose_node_is_lost_continues_on_another_from_its_checkpoint(
    driving_dataset: Path, tmp_path: Path
) -> None:
    """Two worker nodes (the head has no CPU for trials): the node running the trial is killed
    (every process of it, SIGKILL, as a preempted spot node); Tune retries the trial on the
    other node, which continues from the checkpoint the trial last reported, not update 0."""
    from mlflow import MlflowClient

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    sweep = tmp_path / "lost.yaml"
    sweep.write_text(LOST_NODE_SWEEP.format(data=driving_dataset))
    (tmp_path / "cluster").mkdir()
    with local_cluster(tmp_path / "cluster", head_cpus=0, workers=2) as cluster:
        submission = _submit(cluster, [
            "sweep", str(sweep), "--address", "auto", "--max-concurrent", "1",
            "--out", str(tmp_path / "sweeps"), "--tracking-uri", uri, "--experiment", "lost",
        ], _job_dir(tmp_path))
        client = MlflowClient(tracking_uri=uri)
        deadline = time.monotonic() + JOB_TIMEOUT_S
        victim = None
        while victim is None:
            assert time.monotonic() < deadline, "the trial never reported a checkpoint"
            time.sleep(1)
            found = client.get_experiment_by_name("lost")
            runs = client.search_runs([found.experiment_id]) if found else []
            for run in runs:
                steps = [m.step for m in client.get_metric_history(run.info.run_id,
                                                                   "eval/return")]
                if run.data.tags.get("kind") == "train" and max(steps, default=0) >= 750:
                    victim = run  # the 500 report carried the 250 checkpoint
        lost = cluster.node_of(int(victim.data.tags["pid"]))
        assert lost is not cluster.nodes[0], "the head has no CPU for a trial"
        _kill(_session_pids(lost.process.pid), signal.SIGKILL)
        job = _wait(cluster, submission)
    assert "1/1 trials finished" in job["logs"]
    runs = client.search_runs([client.get_experiment_by_name("lost").experiment_id])
    train = sorted((r for r in runs if r.data.tags.get("kind") == "train"),
                   key=lambda r: r.info.start_time)
    first, retry = train
    assert first.info.run_id == victim.info.run_id and first.info.status == "FAILED"
    assert retry.info.status == "FINISHED"
    assert retry.data.tags["ray_node_id"] != first.data.tags["ray_node_id"]
    assert int(retry.data.tags["resumed_from_step"]) >= 500
