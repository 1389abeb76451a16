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

from collections.abc import Callable, Sequence

import numpy as np

from .actions import Prediction, TimedAction, average_rotations

WeightFn = Callable[[Sequence[Prediction], float], np.ndarray]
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
    return factory(**params)


def _one_hot(n: int, index: int) -> np.ndarray:
    w = np.zeros(n)
    w[index] = 1.0
    return w


def _ages(predictions: Sequence[Prediction]) -> np.ndarray:
    return np.array([p.age_steps for p in predictions])


@register("none", "new")
def _newest() -> WeightFn:
    return lambda predictions, t: _one_hot(len(predictions), int(np.argmin(_ages(predictions))))


@register("old")
def _oldest() -> WeightFn:
    return lambda predictions, t: _one_hot(len(predictions), int(np.argmax(_ages(predictions))))


@register("avg")
def _average() -> WeightFn:
    return lambda predictions, t: np.full(len(predictions), 1.0 / len(predictions))


def _normalised(w: np.ndarray) -> np.ndarray:
    return w / w.sum()


@register("rise-act")
def _rise_act(k: float = 0.01) -> WeightFn:
    return lambda predictions, t: _normalised(np.exp(-k * _ages(predictions)))


@register("act")
def _act(k: float = 0.01) -> WeightFn:
    def weights(predictions: Sequence[Prediction], t: float) -> np.ndarray:
        ages = _ages(predictions)
        return _normalised(np.exp(-k * (ages.max() - ages)))

    return weights


@register("hato")
def _hato(tau: float = 0.5) -> WeightFn:
    return lambda predictions, t: _normalised(np.power(tau, _ages(predictions)))


@register("blend")
def _blend() -> WeightFn:
    def weights(predictions: Sequence[Prediction], t: float) -> np.ndarray:
        ages = _ages(predictions)
        if len(predictions) == 1:
            return np.ones(1)
        newest, previous = np.argsort(ages)[:2]
        new, old = predictions[newest], predictions[previous]
        span = old.end_time - new.arrival_time
        fade = 1.0 if span <= 0 else float(np.clip((t - new.arrival_time) / span, 0.0, 1.0))
        w = np.zeros(len(predictions))
        w[newest], w[previous] = fade, 1.0 - fade
        return w

    return weights


def combine(weight_fn: WeightFn, predictions: Sequence[Prediction], t: float) -> TimedAction:
    """Weighted average of positions and widths; rotations averaged on SO(3)."""
    weights = weight_fn(predictions, t)
    if len(predictions) == 1 or np.count_nonzero(weights) == 1:
        p = predictions[int(np.argmax(weights))]
        return TimedAction(t, p.position, p.rotation, p.width, len(predictions))
    positions = np.stack([p.position for p in predictions])
    rotations = np.stack([p.rotation for p in predictions])
    widths = np.array([p.width for p in predictions])
    return TimedAction(
        time=t,
        position=weights @ positions,
        rotation=average_rotations(rotations, weights),
        width=float(weights @ widths),
        num_predictions=len(predictions),
    )
