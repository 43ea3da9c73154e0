"""The runtime's execution providers: ``auto`` takes the fastest one that computes what the CPU
provider computes, never a wrong one, and remembers its trials per model file."""

from __future__ import annotations

import json

import numpy as np
import pytest

from md_exporters import providers, runtime
from md_exporters.providers import ProviderError, Trial
from md_exporters.runtime import OnnxModel
from tests.md_exporters.conftest import Exported


@pytest.fixture(scope="module")
def exported(tiny_unet_run, tmp_path_factory) -> Exported:
    """One export (what is tested is the choice, not the network)."""
    from md_exporters.export import export_onnx

    onnx = tmp_path_factory.mktemp("export-providers") / "model.onnx"
    export_onnx(tiny_unet_run, onnx)
    return Exported(tiny_unet_run, onnx, "unet3d")


class FakeProvider:
    """A second provider over the CPU session: ``exact`` returns the CPU outputs (kept, so
    its calls after the first take no time: the faster one), ``nan`` returns NaN, ``off``
    the outputs times 1.001."""

    def __init__(self, session, mode: str) -> None:
        self.session, self.mode, self.kept = session, mode, {}
        self.calls, self.fed = 0, []

    def run(self, names, feeds):
        self.calls += 1
        self.fed = sorted(feeds)
        key = b"".join(feeds[name].tobytes() for name in self.fed)
        if key not in self.kept:
            self.kept[key] = self.session.run(names, feeds)
        (eps,) = self.kept[key]
        if self.mode == "nan":
            return [np.full_like(eps, np.nan)]
        return [eps * 1.001 if self.mode == "off" else eps]

    def __getattr__(self, name):
        return getattr(self.session, name)


@pytest.fixture
def fake_openvino(monkeypatch, tmp_path):
    """``openvino`` installed, as a :class:`FakeProvider` of the mode the test sets; the
    sessions made, by provider."""
    monkeypatch.setenv("MD_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(providers, "installed", lambda: ["cpu", "openvino"])
    made = {"mode": "exact", "cpu": 0, "openvino": []}
    real = runtime._session

    def session(path, threads, provider):
        cpu = real(path, threads, "cpu")
        if provider == "cpu":
            made["cpu"] += 1
            return cpu
        fake = FakeProvider(cpu, made["mode"])
        made["openvino"].append(fake)
        return fake

    monkeypatch.setattr(runtime, "_session", session)
    return made


def test_with_only_the_cpu_provider_auto_is_cpu_and_tries_nothing(exported, monkeypatch, tmp_path):
    monkeypatch.setenv("MD_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(providers, "installed", lambda: ["cpu"])
    model = OnnxModel.load(exported.onnx)
    assert model.provider == "cpu"
    assert not providers.cache_path().exists()


def test_auto_takes_a_faster_provider_that_computes_the_same(exported, fake_openvino):
    model = OnnxModel.load(exported.onnx)
    assert model.provider == "openvino"
    (trial,) = fake_openvino["openvino"]  # the trial's session is the model's: one compile
    assert model.session is trial and trial.calls == 1 + providers.TRIAL_CALLS
    assert fake_openvino["cpu"] == 1
    x = np.random.default_rng(1).standard_normal((2, model.grid.num_verts, 4)).astype("f4")
    t = np.array([3, 700])
    reference = OnnxModel.load(exported.onnx, provider="cpu")
    np.testing.assert_array_equal(model(x, t), reference(x, t))
    kept = json.loads(providers.cache_path().read_text())
    ((key, trials),) = kept.items()
    assert key.startswith(exported.meta["sha256"])
    assert [t["provider"] for t in trials] == ["cpu", "openvino"]
    assert trials[1]["max_rel_error"] == 0.0 and trials[1]["ms"] < trials[0]["ms"]


@pytest.mark.parametrize("family_run", ["unet3d"], indirect=True)
def test_the_trials_feed_the_label_of_a_model_of_families(exported_families, fake_openvino):
    # the CPU provider's trial, the reference, raises on a missing input: it ran
    model = OnnxModel.load(exported_families.onnx)
    assert model.provider == "openvino"
    (trial,) = fake_openvino["openvino"]
    assert trial.fed == ["label", "t", "x"] and trial.calls == 1 + providers.TRIAL_CALLS
    (trials,) = json.loads(providers.cache_path().read_text()).values()
    assert trials[1]["max_rel_error"] == 0.0


@pytest.mark.parametrize("mode", ["nan", "off"])
def test_auto_never_takes_a_provider_that_computes_otherwise(exported, fake_openvino, mode):
    fake_openvino["mode"] = mode
    model = OnnxModel.load(exported.onnx)
    assert model.provider == "cpu"  # although the fake is faster
    (trial,) = json.loads(providers.cache_path().read_text()).values()
    error = trial[1]["max_rel_error"]
    assert error == float("inf") if mode == "nan" else 9e-4 < error < 1.1e-3


def test_trials_run_once_per_model_file(exported, fake_openvino, monkeypatch):
    OnnxModel.load(exported.onnx)
    monkeypatch.setattr(providers, "run_trials", lambda *args: pytest.fail("tried again"))
    assert OnnxModel.load(exported.onnx).provider == "openvino"
    assert fake_openvino["openvino"][-1].calls == 0  # chosen from the cache, not called
    # another model file (its sha256) is tried afresh
    kept = json.loads(providers.cache_path().read_text())
    providers.cache_path().write_text(json.dumps({"other" + k: v for k, v in kept.items()}))
    with pytest.raises(pytest.fail.Exception, match="tried again"):
        OnnxModel.load(exported.onnx)


@pytest.mark.parametrize("cache", ["not json", "[1, 2]", '{"KEY": [{"provider": "cpu"}]}'])
def test_a_damaged_cache_means_the_trials_run_again(exported, fake_openvino, cache):
    import onnxruntime

    providers.cache_path().parent.mkdir(parents=True)
    key = f"{exported.meta['sha256']} onnxruntime {onnxruntime.__version__} threads default"
    providers.cache_path().write_text(cache.replace("KEY", key))
    assert OnnxModel.load(exported.onnx).provider == "openvino"
    (session,) = fake_openvino["openvino"]
    assert session.calls == 1 + providers.TRIAL_CALLS  # tried, not read from the cache


def test_a_trial_is_correct_within_the_parity_bound():
    assert Trial("openvino", providers.PARITY, 1.0).correct
    assert not Trial("openvino", 2 * providers.PARITY, 1.0).correct
    assert not Trial("openvino", float("inf"), 1.0).correct


def test_an_unknown_or_missing_provider_is_one_line_naming_the_fix(exported, monkeypatch):
    monkeypatch.setattr(providers, "installed", lambda: ["cpu"])
    with pytest.raises(ProviderError, match="unknown provider 'cuda'; use one of auto, cpu"):
        OnnxModel.load(exported.onnx, provider="cuda")
    with pytest.raises(ProviderError, match="not installed: pip uninstall -y onnxruntime && pip"):
        OnnxModel.load(exported.onnx, provider="openvino")


def test_a_provider_that_cannot_run_the_graph_is_not_chosen(exported, fake_openvino, monkeypatch):
    real = runtime._session

    def failing(path, threads, provider):
        if provider == "openvino":
            raise RuntimeError("cannot compile the graph")
        return real(path, threads, provider)

    monkeypatch.setattr(runtime, "_session", failing)
    assert OnnxModel.load(exported.onnx).provider == "cpu"
    (trials,) = json.loads(providers.cache_path().read_text()).values()
    assert trials[1] == {"provider": "openvino", "max_rel_error": float("inf"), "ms": float("inf")}
