"""Temporal ensembling: how overlapping chunks' predictions for one instant are weighted.

Each mode maps the predictions for an instant (oldest first) to weights. Ages are in action
steps: age = (t - capture time of the chunk's frame) / dt, so an older chunk has a larger age.

| mode       | weights (normalised)            | who weighs more                                 |
|------------|---------------------------------|-------------------------------------------------|
| none, new  | newest only                     | newest                                          |
| old        | oldest only                     | oldest                                          |
| avg        | equal                           | nobody                                          |
| rise-act   | exp(-k * age), k = 0.01         | newer (the official RISE "act" mode)            |
| act        | exp(-k * (oldest age - age))    | older (original ACT: w_i = exp(-k i), i = 0 oldest) |
| hato       | tau ** age, tau = 0.5           | newer, strongly                                 |
| blend      | linear cross-fade old -> new    | old at the new chunk's arrival, new at the old chunk's end |
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable, Sequence

from .actions import Prediction, TimedAction
from .tick_math import mean_rotation, weighted_sum

# Weights are plain floats: they are computed on the control thread every tick (tick_math.py says why).
WeightFn = Callable[[Sequence[Prediction], float], list[float]]
_REGISTRY: dict[str, Callable[..., WeightFn]] = {}


def register(*names: str):
    def wrap(factory: Callable[..., WeightFn]) -> Callable[..., WeightFn]:
        for name in names:
            _REGISTRY[name] = factory
        return factory

    return wrap


def available_modes() -> list[str]:
    return sorted(_REGISTRY)


def ensembler(mode: str, **params: float) -> WeightFn:
    """The weight function registered under `mode`, with its parameters (k, tau)."""
    try:
        factory = _REGISTRY[mode]
    except KeyError:
        raise ValueError(f"unknown ensembling mode {mode!r}; choose one of {available_modes()}") from None
    try:
        return factory(**params)
    except TypeError:  # a parameter this mode does not take
        taken = list(inspect.signature(factory).parameters)
        raise ValueError(f"ensembling mode {mode!r} takes {taken or 'no parameters'}, got {sorted(params)}") from None


def _one_hot(n: int, index: int) -> list[float]:
    w = [0.0] * n
    w[index] = 1.0
    return w


def _ages(predictions: Sequence[Prediction]) -> list[float]:
    return [p.age_steps for p in predictions]


def _argmin(values: list[float]) -> int:
    return min(range(len(values)), key=values.__getitem__)  # the first of equals, as numpy's argmin


def _argmax(values: list[float]) -> int:
    return max(range(len(values)), key=values.__getitem__)


@register("none", "new")
def _newest() -> WeightFn:
    return lambda predictions, t: _one_hot(len(predictions), _argmin(_ages(predictions)))


@register("old")
def _oldest() -> WeightFn:
    return lambda predictions, t: _one_hot(len(predictions), _argmax(_ages(predictions)))


@register("avg")
def _average() -> WeightFn:
    return lambda predictions, t: [1.0 / len(predictions)] * len(predictions)


def _normalised(w: list[float]) -> list[float]:
    total = sum(w)
    return [x / total for x in w]


def _check_k(k: float) -> None:
    # a negative k would favour the chunks the mode is meant to weigh less
    if not (isinstance(k, int | float) and math.isfinite(k) and k >= 0):
        raise ValueError(f"ensembling parameter k must be a finite number >= 0, got {k!r}")


def _from_newest(ages: list[float]) -> list[float]:
    """Ages relative to the newest prediction's: the same normalised weights, and the newest weighs
    exactly 1 before normalising, so no k or tau can underflow every weight to 0."""
    newest = min(ages)
    return [a - newest for a in ages]


@register("rise-act")
def _rise_act(k: float = 0.01) -> WeightFn:
    _check_k(k)
    return lambda predictions, t: _normalised([math.exp(-k * a) for a in _from_newest(_ages(predictions))])


@register("act")
def _act(k: float = 0.01) -> WeightFn:
    _check_k(k)

    def weights(predictions: Sequence[Prediction], t: float) -> list[float]:
        ages = _ages(predictions)
        oldest = max(ages)
        return _normalised([math.exp(-k * (oldest - a)) for a in ages])

    return weights


@register("hato")
def _hato(tau: float = 0.5) -> WeightFn:
    # tau ** age: 0 would zero every weight, above 1 would favour old chunks, below 0 is not real
    if not (isinstance(tau, int | float) and 0 < tau <= 1):
        raise ValueError(f"ensembling parameter tau must be a number in (0, 1], got {tau!r}")
    return lambda predictions, t: _normalised([tau**a for a in _from_newest(_ages(predictions))])


@register("blend")
def _blend() -> WeightFn:
    def weights(predictions: Sequence[Prediction], t: float) -> list[float]:
        ages = _ages(predictions)
        if len(predictions) == 1:
            return [1.0]
        newest, previous = sorted(range(len(ages)), key=ages.__getitem__)[:2]
        new, old = predictions[newest], predictions[previous]
        span = old.end_time - new.arrival_time
        fade = 1.0 if span <= 0 else min(1.0, max(0.0, (t - new.arrival_time) / span))
        w = [0.0] * len(predictions)
        w[newest], w[previous] = fade, 1.0 - fade
        return w

    return weights


def combine(weight_fn: WeightFn, predictions: Sequence[Prediction], t: float) -> TimedAction:
    """Weighted average of positions and widths; rotations averaged on SO(3)."""
    weights = weight_fn(predictions, t)
    if len(predictions) == 1 or sum(1 for w in weights if w != 0) == 1:
        p = predictions[_argmax(weights)]
        return TimedAction(t, p.position, p.rotation, p.width, len(predictions))
    return TimedAction(
        time=t,
        position=weighted_sum(weights, [p.position for p in predictions]),  # type: ignore[arg-type]
        rotation=mean_rotation([p.rotation for p in predictions], weights),
        width=sum(w * p.width for w, p in zip(weights, predictions, strict=True)),
        num_predictions=len(predictions),
    )
