"""Session-wide test defaults, set before any test module imports numpy or torch.

One BLAS/OpenMP thread per process on this 2-core machine (scripts/test sets the same; this covers
a bare `pytest`). Rendering is left to the code: highway-env 1.12 draws black frames under
SDL_VIDEODRIVER=dummy, so nothing here forces a video driver.
"""

import os
import sys
from collections.abc import Iterator
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")


import cpu_durations  # noqa: E402  (tests/ is on sys.path, as for toy_tasks: no __init__.py)
import pytest  # noqa: E402  (after the thread settings above, on purpose)


@pytest.fixture(scope="session", autouse=True)
def mlflow_store(tmp_path_factory: pytest.TempPathFactory) -> str:
    """Every tracked command in the tests logs to a throwaway SQLite store, never ./mlflow.db."""
    uri = f"sqlite:///{tmp_path_factory.mktemp('mlflow') / 'mlflow.db'}"
    os.environ["MLFLOW_TRACKING_URI"] = uri
    return uri


@pytest.fixture(scope="session")
def driving_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real dataset from the driving world (10 episodes of ≤ 80 steps, 2 shards, town03 at 20
    vehicles, 8 expert / 2 random), written in-process by the collector class (no Ray).

    Under pytest-xdist the test processes share one copy: the first to get here collects it
    into the run's common temp folder under a file lock, the others read it (tests only read
    it; one that writes copies it first)."""
    from filelock import FileLock

    from didrive.platform.collect import CollectConfig, collect_in_process

    config = CollectConfig(episodes=10, densities=(20,), shard_episodes=5, max_steps=80, seed=3)
    if "PYTEST_XDIST_WORKER" not in os.environ:  # one test process
        return Path(collect_in_process(config, tmp_path_factory.mktemp("driving") / "ds"))
    root = tmp_path_factory.getbasetemp().parent / "driving"
    root.mkdir(exist_ok=True)
    done = root / "collected"
    with FileLock(str(root / "lock")):
        if not done.is_file():
            collect_in_process(config, root / "ds")
            done.touch()
    return root / "ds"


FILE_SECONDS: dict[str, float] = {
    "test_cluster.py": 196, "test_collect.py": 185, "test_pipeline.py": 176,
    "test_q_baselines.py": 168, "test_plan.py": 156, "test_didrive.py": 156,
    "test_data_parallel.py": 140, "test_sweep.py": 126, "test_reliability_eval.py": 125,
    "test_reliability_sweep.py": 123, "test_evaluate.py": 117, "test_data_parallel_pipeline.py": 95,
    "test_collisions.py": 83, "test_fast_identity.py": 74, "test_resume.py": 72,
    "test_suite_ray.py": 71, "test_diffusion_ql.py": 67, "test_reliability_jobs.py": 63,
    "test_suite.py": 57, "test_supervisor.py": 55, "test_branches_ray.py": 54,
    "test_sweep_resume.py": 53, "test_reliability_signals.py": 46, "test_allocator.py": 42,
    "test_maps.py": 39,
}
"""Seconds per test file of a serial run (`--durations=0`, 2026-12-24 11:39, AMD EPYC 2 cores;
test_data_parallel_pipeline.py from the quiet run at fb508d7): the weights by which xdist's
processes and the Ray shards get their files. A file not named weighs UNLISTED_SECONDS."""
UNLISTED_SECONDS = 10.0
SLOWEST_FILES = tuple(sorted(FILE_SECONDS, key=lambda name: -FILE_SECONDS[name]))
"""Under `scripts/test -n 2 --dist loadfile --no-loadscope-reorder` xdist hands whole files to
its processes in collection order: the longest first, so that they end together."""


def shard_of_files(names: set[str], shards: int) -> dict[str, int]:
    """Each file's shard (0-based) of `shards`, the heaviest first onto the lightest shard (the
    longest-processing-time rule), ties by name: every process that collected the same files
    computes the same split."""
    load = [0.0] * shards
    shard = {}
    for name in sorted(names, key=lambda n: (-FILE_SECONDS.get(n, UNLISTED_SECONDS), n)):
        lightest = min(range(shards), key=lambda k: (load[k], k))
        shard[name] = lightest
        load[lightest] += FILE_SECONDS.get(name, UNLISTED_SECONDS)
    return shard


TESTS = Path(__file__).parent
PLAIN_FILES = frozenset({
    "test_ablation.py", "test_algorithm_contract.py", "test_algorithms_core.py",
    "test_allreduce_bench.py", "test_branching.py", "test_checkpoint.py", "test_collisions.py",
    "test_compute.py", "test_conflict_ttc.py", "test_cpu_durations.py", "test_cross_check.py",
    "test_data_export.py", "test_data_format.py", "test_data_parallel_algorithms.py",
    "test_data_parallel_bench.py", "test_data_stats_cli.py",
    "test_devices.py", "test_diagnostics.py", "test_didrive.py", "test_didrive_known_answer.py",
    "test_diffusion_ql.py", "test_expert.py", "test_fast_identity.py", "test_faults.py",
    "test_heavy_tail.py", "test_heldout.py", "test_hypotheses.py", "test_json_output.py",
    "test_lanes.py",
    "test_layering.py", "test_maps.py", "test_optidice.py", "test_packaging.py", "test_paper.py",
    "test_plan_power.py", "test_q_baselines.py", "test_qgpo.py", "test_report.py",
    "test_resume.py", "test_runfolder.py", "test_suite.py", "test_train.py", "test_types.py",
    "test_world_env.py",
})
"""Test files that never start Ray (in-process work: algorithms, the world, the format, the
planner's arithmetic, mypy, `didrive train` in subprocesses). `scripts/test` runs them as the
plain lane beside the Ray lane (every other file); a file not named here is in the Ray lane,
which is always safe. The plain lane fails any test after which Ray is running in its process
(`_plain_lane_starts_no_ray`)."""


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--lane", choices=("ray", "plain"), default=None,
        help="only the tests that may start Ray (ray) or those that never do (plain, "
             "PLAIN_FILES in tests/conftest.py); scripts/test runs the two side by side")
    parser.addoption(
        "--shard", default=None, metavar="K/N",
        help="with --lane ray: only the K-th of N shards of its files (1-based; split by "
             "FILE_SECONDS in tests/conftest.py), each shard its own process and local Ray")
    parser.addoption(
        "--cpu-durations", type=int, default=0, metavar="N",
        help="list the N tests that used the most CPU (this process tree's, tests/"
             "cpu_durations.py); 0: off")


def pytest_configure(config: pytest.Config) -> None:
    cpu_durations.configure(config)
    _shard_option(config)  # a bad --shard is a usage error before collection


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    lane = config.getoption("--lane")
    if lane is not None:
        missing = sorted(name for name in PLAIN_FILES if not (TESTS / name).is_file())
        if missing:
            raise pytest.UsageError(f"PLAIN_FILES names no test file: {', '.join(missing)}")
        plain = lane == "plain"
        in_lane = [item for item in items if (item.path.name in PLAIN_FILES) == plain]
        index, shards = _shard_option(config)
        if shards > 1:
            shard = shard_of_files({item.path.name for item in in_lane}, shards)
            in_lane = [item for item in in_lane if shard[item.path.name] == index]
        kept = set(map(id, in_lane))
        deselected = [item for item in items if id(item) not in kept]
        if deselected:
            config.hook.pytest_deselected(items=deselected)
            items[:] = in_lane
    if "PYTEST_XDIST_WORKER" not in os.environ:  # one process: the files in their own order
        return
    rank = {name: i for i, name in enumerate(SLOWEST_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: files keep order


def _shard_option(config: pytest.Config) -> tuple[int, int]:
    """(0-based shard, shard count) from `--shard K/N`; (0, 1) without it."""
    value = config.getoption("--shard")
    if value is None:
        return 0, 1
    if config.getoption("--lane") != "ray":
        raise pytest.UsageError("--shard splits the Ray lane: give it with --lane ray")
    try:
        k, n = (int(part) for part in value.split("/"))
    except ValueError:
        raise pytest.UsageError(f"--shard: K/N with integers, got {value!r}") from None
    if not 1 <= k <= n:
        raise pytest.UsageError(f"--shard: need 1 <= K <= N, got {value!r}")
    return k - 1, n


@pytest.fixture(autouse=True)
def _plain_lane_starts_no_ray(request: pytest.FixtureRequest) -> Iterator[None]:
    """In the plain lane, a test after which Ray runs in this process is an error: its file
    belongs in the Ray lane (out of PLAIN_FILES), where Ray tests run one at a time."""
    yield
    if request.config.getoption("--lane") != "plain":
        return
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        ray.shutdown()
        pytest.fail(f"{request.node.path.name} started Ray: take it out of PLAIN_FILES "
                    "(tests/conftest.py)")
