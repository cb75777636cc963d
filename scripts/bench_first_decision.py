"""The cost of a selection="first" decision, K = 32 candidates drawn against one (issue 28).

`.venv/bin/python scripts/bench_first_decision.py [--batch B] [--repeats R]`: an untrained
paper-size DiDrive with 3DICE (weights do not change timing), one torch thread. Before the
change a "first" decision sampled all K guided candidates and kept the first: exactly
`sample_actions(obs, scale, select=False)`, which still samples K. After it, `act` samples one.
Both run interleaved in this one process on the same observations, so the ratio is measured side
by side; the medians of R rounds after one warm-up each.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from didrive.algorithms.base import Spec
from didrive.algorithms.registry import make_algorithm, make_config
from didrive.data.layout import OBS_DIM


def seconds(call: Callable[[], object]) -> float:
    start = time.perf_counter()
    call()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=4, help="states per decision (lockstep)")
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    torch.set_num_threads(1)
    agent = make_algorithm("didrive", Spec(OBS_DIM, 2), make_config("didrive", {}))
    assert agent.config.selection == "first" and agent.config.candidates == 32
    obs = torch.randn(args.batch, OBS_DIM)
    scale = agent.config.guidance_scale
    def all_k() -> object:
        return agent.sample_actions(obs, scale, select=False)

    def one() -> object:
        return agent.act(obs)

    with torch.inference_mode():
        all_k(), one()
        before = [seconds(all_k) for _ in range(args.repeats)]
        after = [seconds(one) for _ in range(args.repeats)]
        for _ in range(args.repeats):  # interleaved too, against drift in the machine's load
            before.append(seconds(all_k))
            after.append(seconds(one))
    b, a = statistics.median(before), statistics.median(after)
    print(f"batch {args.batch}, {2 * args.repeats} rounds each: K=32 then first "
          f"{1000 * b:.2f} ms, one candidate {1000 * a:.2f} ms per decision: {b / a:.2f}x")


if __name__ == "__main__":
    main()
