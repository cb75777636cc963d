"""Gathered weights in another dtype: what `inference_dtype` does to the fused sampler."""

from __future__ import annotations

from typing import Any, TypeVar

import torch

_T = TypeVar("_T")


def cast_tensors(holder: _T, dtype: torch.dtype, keep: tuple[str, ...] = ()) -> _T:
    """A shallow copy of an object of gathered weights with every floating tensor attribute
    (also inside tuples and lists) cast to `dtype`; attributes named in `keep` are shared."""

    def cast(value: Any) -> Any:
        if isinstance(value, torch.Tensor) and value.is_floating_point():
            return value.to(dtype)
        if isinstance(value, tuple | list):
            return type(value)(cast(item) for item in value)
        return value

    clone = object.__new__(type(holder))
    clone.__dict__.update({name: value if name in keep else cast(value)
                           for name, value in vars(holder).items()})
    return clone
