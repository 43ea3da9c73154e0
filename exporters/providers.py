"""onnxruntime execution providers for the runtime, and ``auto``'s choice among them.

``auto`` is the fastest installed provider whose outputs match onnxruntime's CPU provider on
the model: each installed one is tried once per model file (its sha256), onnxruntime
version and thread count, on a seeded batch-1 call, and the trials are kept in
``<cache>/providers.json`` (:func:`mdcore.cache.cache_dir`), so later loads choose at once.
A provider whose outputs differ by more than :data:`PARITY` (relative to the largest output)
or hold NaN is never chosen: OpenVINO's ran a graph of an older export to all NaN
(docs/deploy.md).
"""

from __future__ import annotations

import contextlib
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from md_exporters.openvino_graph import REWRITE
from mdcore.atomic import atomic_write
from mdcore.cache import cache_dir
from mdcore.errors import MdError

#: the onnxruntime providers md configures: name -> onnxruntime's provider id
PROVIDERS = {"cpu": "CPUExecutionProvider", "openvino": "OpenVINOExecutionProvider"}

#: the providers that are another runtime behind an onnxruntime session's ``run``: name -> the
#: Python package it needs (:mod:`md_exporters.openvino_session`)
NATIVE = {"openvino-native": "openvino"}

#: largest relative difference from the CPU provider that ``auto`` accepts
PARITY = 1e-4

#: timed calls of a trial, after one warm-up (the median counts)
TRIAL_CALLS = 3

#: how to install each provider that is not onnxruntime's own
INSTALL = {
    "openvino": "pip uninstall -y onnxruntime && pip install onnxruntime-openvino "
    "(it replaces onnxruntime; docs/deploy.md)",
    "openvino-native": "pip install openvino (beside onnxruntime; docs/deploy.md)",
}


class ProviderError(MdError):
    """A provider asked for that is unknown or not installed."""


@dataclass(frozen=True)
class Trial:
    """One provider on one model: its relative difference from the CPU provider (NaN held:
    ``inf``) and the median ms of a batch-1 call."""

    provider: str
    max_rel_error: float
    ms: float

    @property
    def correct(self) -> bool:
        return self.max_rel_error <= PARITY


def installed() -> list[str]:
    """The names of :data:`PROVIDERS` this onnxruntime offers, ``cpu`` first, then those of
    :data:`NATIVE` whose package is installed."""
    import importlib.util

    import onnxruntime as ort

    available = set(ort.get_available_providers())
    names = [name for name, provider in PROVIDERS.items() if provider in available]
    return names + [name for name, package in NATIVE.items() if importlib.util.find_spec(package)]


def check_provider(name: str) -> None:
    """:raises ProviderError: ``name`` is not ``auto`` or an installed provider; the message
    says how to install it."""
    if name == "auto" or name in installed():
        return
    if name not in PROVIDERS and name not in NATIVE:
        known = ", ".join(["auto", *PROVIDERS, *NATIVE])
        raise ProviderError(f"unknown provider {name!r}; use one of {known}")
    raise ProviderError(f"the {name} provider is not installed: {INSTALL[name]}")


def provider_config(name: str, threads: int | None) -> tuple[str, dict[str, str]]:
    """onnxruntime's (provider id, options) for ``name``: OpenVINO on the CPU in float32
    (its default may compute in bf16 or fp16 where the CPU has them)."""
    if name == "openvino":
        options = {"device_type": "CPU", "precision": "FP32"}
        if threads is not None:
            options["num_of_threads"] = str(threads)
        return PROVIDERS[name], options
    return PROVIDERS[name], {}


def choose(
    sha256: str, threads: int | None, make_session: Any, num_verts: int, num_classes: int = 0
) -> str:
    """``auto``'s provider for the model file of ``sha256``: ``cpu`` when nothing else is
    installed, else the fastest correct :class:`Trial`, from the cache or tried now.

    :param make_session: ``(provider name) -> session``, the runtime's own session factory.
    :param num_verts: V of the model's grid, for the trial's input x [1, V, 4].
    :param num_classes: the model's families (its graph's ``label`` input); 0: none.
    """
    names = installed()
    if names == ["cpu"]:
        return "cpu"
    import onnxruntime as ort

    # the graph rewrite's tag: OpenVINO runs a rewritten copy, tried again when it changes
    key = f"{sha256} onnxruntime {ort.__version__} threads {threads or 'default'} {REWRITE}"
    cache = _read_cache()
    trials = _cached_trials(cache.get(key))
    if {trial.provider for trial in trials} != set(names):
        trials = run_trials(names, make_session, num_verts, num_classes)
        cache[key] = [asdict(trial) for trial in trials]
        _write_cache(cache)
    return min((trial for trial in trials if trial.correct), key=lambda t: t.ms).provider


def run_trials(
    names: list[str], make_session: Any, num_verts: int, num_classes: int = 0
) -> list[Trial]:
    """Each provider of ``names`` (``cpu`` first, the reference) on one seeded batch-1 call,
    of the first family for a model of ``num_classes`` families."""
    rng = np.random.default_rng(0)
    feeds = {
        "x": rng.standard_normal((1, num_verts, 4)).astype(np.float32),
        "t": np.array([500], dtype=np.int64),
    }
    if num_classes:
        feeds["label"] = np.array([0], dtype=np.int64)
    reference = None
    trials = []
    for name in names:
        try:
            session = make_session(name)
            eps = session.run(["eps"], feeds)[0]  # the warm-up: some providers compile here
            times = []
            for _ in range(TRIAL_CALLS):
                began = time.perf_counter()
                session.run(["eps"], feeds)
                times.append((time.perf_counter() - began) * 1e3)
        except Exception:
            if name == "cpu":
                raise  # the reference: its errors are the runtime's to report
            # a provider that cannot load or run the graph is one auto does not choose
            trials.append(Trial(name, float("inf"), float("inf")))
            continue
        if reference is None:
            reference = eps
        ms = sorted(times)[len(times) // 2]
        trials.append(Trial(name, max_relative_error(eps, reference), ms))
    return trials


def max_relative_error(got: np.ndarray, expected: np.ndarray) -> float:
    """``max|got - expected| / max|expected|``; ``inf`` for another shape or a value that is
    NaN or infinite (md export's parity figure and a provider trial's)."""
    if got.shape != expected.shape or not np.isfinite(got).all():
        return float("inf")
    scale = max(float(np.abs(expected).max()), 1e-12)
    return float(np.abs(got - expected).max()) / scale


def _cached_trials(entries: Any) -> list[Trial]:
    """The trials a cache entry holds; none where it is not what :func:`choose` wrote."""
    try:
        return [
            Trial(str(e["provider"]), float(e["max_rel_error"]), float(e["ms"])) for e in entries
        ]
    except (TypeError, KeyError, ValueError):
        return []


def cache_path() -> Path:
    return cache_dir() / "providers.json"


def _read_cache() -> dict[str, list[dict[str, Any]]]:
    """The kept trials; an unreadable cache is no cache (the trials run again)."""
    try:
        data = json.loads(cache_path().read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def _write_cache(cache: dict[str, list[dict[str, Any]]]) -> None:
    text = json.dumps(cache, indent=1, sort_keys=True)
    # a read-only cache folder costs the next load a trial, nothing else
    with contextlib.suppress(MdError):
        atomic_write(cache_path(), lambda tmp: tmp.write_text(text, encoding="utf-8"))
