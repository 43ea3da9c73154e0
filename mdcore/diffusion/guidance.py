"""Families and classifier-free guidance (Ho & Salimans 2022): one network predicts both the
noise of a family and the unconditional noise (label ``num_classes``, "no family", which
training gives a share of its samples), and sampling mixes the two,
``eps = eps(x, none) + scale * (eps(x, family) - eps(x, none))``: scale 0 is the
unconditional model, 1 the family's, more pushes further toward the family.
Array-generic, like the loop it feeds.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from mdcore.diffusion.arrays import Array, concatenate, full_labels
from mdcore.diffusion.loop import PredictEps
from mdcore.errors import FieldError

#: ``predict(x [B, V, C], t [B], label [B] or None) -> eps [B, V, C]``
PredictLabelled = Callable[[Array, Array, Array | None], Array]


def family_label(families: Sequence[str], family: str | None) -> int | None:
    """The label of ``family`` among a model's ``families`` (its index); None for no family.

    :raises FieldError: a family the model was not trained on, or any family for a model
        trained without."""
    if family is None:
        return None
    if not families:
        raise FieldError(
            "family", family, "this model was trained without families; sample it without one"
        )
    if family not in families:
        raise FieldError("family", family, f"the model's families are {', '.join(families)}")
    return families.index(family)


def guided(
    predict: PredictLabelled, label: int | None, num_classes: int, scale: float
) -> PredictEps:
    """``predict_eps(x, t)`` of the generation loop for ``label`` (None: no family, for
    which ``predict`` is called as ``predict(x, t)``) at guidance ``scale``; a scale other
    than 0 and 1 runs both terms as one call on twice the batch."""
    if label is None:
        return predict
    if scale in (0, 1):
        label = label if scale == 1 else num_classes
        return lambda x, t: predict(x, t, full_labels(label, len(x), x))

    def eps(x: Array, t: Array) -> Array:
        b = len(x)
        labels = concatenate([full_labels(label, b, x), full_labels(num_classes, b, x)])
        both = predict(concatenate([x, x]), concatenate([t, t]), labels)
        family, unconditional = both[:b], both[b:]
        return unconditional + scale * (family - unconditional)

    return eps


def family_fields(family: str | None, guidance: float) -> dict[str, object]:
    """What a sample of ``family`` records of it (samples.jsonl, the grid record): nothing
    for no family, so an unconditional model's files are what they were before families."""
    return {} if family is None else {"family": family, "guidance": guidance}


def calls_per_step(label: int | None, scale: float) -> int:
    """Network batch rows per sample and step: 2 where :func:`guided` runs both terms."""
    return 1 if label is None or scale in (0, 1) else 2
