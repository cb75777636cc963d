"""The loopback all-reduce bench: a real gloo group of processes on this host."""

import math

import pytest

from didrive.platform.bench.allreduce import AllReduceFigure, measure_allreduce


def test_two_gloo_processes_sum_their_tensors_and_the_figure_is_the_bus_bandwidth() -> None:
    figure = measure_allreduce(400_003, workers=2, repeats=3, warmup=1)
    assert figure.checked  # each process held 1 + 2 after the first all-reduce
    assert figure.tensor_bytes == 400_000  # whole float32 values
    assert figure.workers == 2 and figure.repeats == 3
    assert 0 < figure.seconds < 10
    # the ring's traffic through each link: 2 (N - 1) / N of the bytes, here 1x
    assert figure.bus_bytes_per_second == pytest.approx(400_000 / figure.seconds)
    assert math.isfinite(figure.bus_gbit) and figure.bus_gbit > 0


def test_the_bus_share_grows_with_the_workers() -> None:
    four = AllReduceFigure(workers=4, tensor_bytes=1_000_000, repeats=1, seconds=0.001,
                           checked=True)
    assert four.bus_bytes_per_second == pytest.approx(1.5e9)
    assert four.bus_gbit == pytest.approx(12.0)


@pytest.mark.parametrize(("tensor_bytes", "workers", "repeats"), [(10, 1, 1), (2, 2, 1),
                                                                   (10, 2, 0)])
def test_bad_arguments_are_refused_before_any_process_starts(
    tensor_bytes: int, workers: int, repeats: int
) -> None:
    with pytest.raises(ValueError):
        measure_allreduce(tensor_bytes, workers=workers, repeats=repeats)
