"""Session-wide test defaults, set before any test module imports numpy or torch.

One BLAS/OpenMP thread per process on this 2-core machine (scripts/test sets the same; this covers
a bare `pytest`). Rendering is left to the code: highway-env 1.12 draws black frames under
SDL_VIDEODRIVER=dummy, so nothing here forces a video driver.
"""

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")


import pytest  # noqa: E402  (after the thread settings above, on purpose)


@pytest.fixture(scope="session", autouse=True)
def mlflow_store(tmp_path_factory: pytest.TempPathFactory) -> str:
    """Every tracked command in the tests logs to a throwaway SQLite store, never ./mlflow.db."""
    uri = f"sqlite:///{tmp_path_factory.mktemp('mlflow') / 'mlflow.db'}"
    os.environ["MLFLOW_TRACKING_URI"] = uri
    return uri


@pytest.fixture(scope="session")
def driving_dataset(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    """A real dataset from the driving world (10 episodes of ≤ 80 steps, 2 shards, town03 at 20
    vehicles, 8 expert / 2 random), written in-process by the collector class (no Ray)."""
    from didrive.platform.collect import CollectConfig, collect_in_process

    config = CollectConfig(episodes=10, densities=(20,), shard_episodes=5, max_steps=80, seed=3)
    return collect_in_process(config, tmp_path_factory.mktemp("driving") / "ds")
