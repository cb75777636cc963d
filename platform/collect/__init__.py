"""Offline dataset collection: a pure plan, an episode recorder, Ray collector actors, a driver.

- `plan.py`: `CollectConfig`, presets, the deterministic plan of episodes and shards, the time
  estimate (no Ray, no I/O).
- `recorder.py`: `record_episode` and `ShardCollector`, which runs a shard's episodes and writes
  the shard atomically (plain Python).
- `driver.py`: `CollectorActor` (ShardCollector as a Ray actor), the fault-tolerant driver
  `collect()` and the manifest and resume logic.

The names below are the package's public API; import them from `didrive.platform.collect`.
"""

from didrive.data.manifest import MANIFEST_NAME
from didrive.platform.collect.driver import (
    DEFAULT_RESTARTS,
    CollectError,
    CollectorActor,
    CollectResult,
    PlanMismatchError,
    RunOptions,
    ShardTimeoutError,
    check_plan,
    collect,
    prepare_output,
)
from didrive.platform.collect.plan import (
    PRESETS,
    CollectConfig,
    CollectionPlan,
    EpisodePlan,
    Estimate,
    ShardPlan,
    assign_policies,
    episode_seed,
    estimate,
    expert_counts,
    format_seconds,
    make_plan,
    policy_seed,
    shard_name,
    world_config,
)
from didrive.platform.collect.recorder import (
    COLLECT_PACKAGES,
    EpisodeBuffers,
    FaultInjection,
    ShardCollector,
    ShardTask,
    collect_in_process,
    new_manifest,
    record_episode,
    shard_attrs,
)

__all__ = [
    "COLLECT_PACKAGES",
    "DEFAULT_RESTARTS",
    "MANIFEST_NAME",
    "PRESETS",
    "CollectConfig",
    "CollectError",
    "CollectResult",
    "CollectionPlan",
    "CollectorActor",
    "EpisodeBuffers",
    "EpisodePlan",
    "Estimate",
    "FaultInjection",
    "PlanMismatchError",
    "RunOptions",
    "ShardCollector",
    "ShardPlan",
    "ShardTask",
    "ShardTimeoutError",
    "assign_policies",
    "check_plan",
    "collect",
    "collect_in_process",
    "episode_seed",
    "estimate",
    "expert_counts",
    "format_seconds",
    "make_plan",
    "new_manifest",
    "policy_seed",
    "prepare_output",
    "record_episode",
    "shard_attrs",
    "shard_name",
    "world_config",
]
