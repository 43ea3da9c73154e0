"""The registry: discovery, duplicates, broken plugins, blocking, look-up errors."""

from __future__ import annotations

import json
import sys

import pytest

import mdcore
from mdcore import hookimpl
from mdcore.registry import (
    KINDS,
    Deferred,
    PluginError,
    PluginLoadWarning,
    Registry,
    UnknownComponentError,
)
from tests.conftest import run_md, write_distribution


class TwoSamplers:
    @hookimpl
    def md_register_samplers(self, register):
        register("alpha", lambda schedule: ("alpha", schedule), description="first")
        register("beta", lambda schedule: ("beta", schedule))


def bare(*plugins, **kwargs) -> Registry:
    return Registry(plugins=plugins, builtins=False, entry_points=False, **kwargs)


def test_registered_factory_is_returned_by_get():
    registry = bare(("two", TwoSamplers()))
    assert registry.get("sampler", "alpha")("s") == ("alpha", "s")
    assert registry.names("sampler") == ["alpha", "beta"]
    entry = registry.entry("sampler", "alpha")
    assert (entry.provider, entry.description) == ("two", "first")


def test_duplicate_name_error_names_both_providers():
    class Again:
        @hookimpl
        def md_register_samplers(self, register):
            register("alpha", lambda schedule: None)

    registry = bare(("first-dist==1.0", TwoSamplers()), ("second-dist==2.0", Again()))
    with pytest.raises(PluginError) as err:
        registry.load()
    message = str(err.value)
    assert "alpha" in message and "first-dist==1.0" in message and "second-dist==2.0" in message


def test_unknown_name_lists_known_ones():
    registry = bare(("two", TwoSamplers()))
    with pytest.raises(UnknownComponentError) as err:
        registry.get("sampler", "gamma")
    assert str(err.value) == "unknown sampler 'gamma'; known: alpha, beta"
    with pytest.raises(UnknownComponentError, match="kinds are: grid, extractor"):
        registry.get("sample", "alpha")
    # pick checks a name it is given, so a verb fails before it starts its work
    assert registry.pick("sampler", "beta", "cpu") == "beta"
    with pytest.raises(UnknownComponentError, match="unknown sampler 'gamma'; known: alpha"):
        registry.pick("sampler", "gamma", "cpu")


def test_unknown_name_of_default_registry_lists_builtins():
    with pytest.raises(UnknownComponentError) as err:
        mdcore.get("grid", "no-such-grid")
    assert "bcc" in str(err.value)


def test_names_must_be_kebab_case():
    class Bad:
        @hookimpl
        def md_register_grids(self, register):
            register("My_Grid", lambda resolution: None)

    with pytest.raises(PluginError, match="kebab-case"):
        bare(("bad", Bad())).load()


def test_disable_by_plugin_and_by_component_name():
    assert bare(("two", TwoSamplers()), disabled=["two"]).names("sampler") == []
    assert bare(("two", TwoSamplers()), disabled=["beta"]).names("sampler") == ["alpha"]


def test_disable_from_environment(monkeypatch):
    monkeypatch.setenv("MD_DISABLE_PLUGINS", " beta , other")
    assert bare(("two", TwoSamplers())).names("sampler") == ["alpha"]


def test_describe_lists_every_kind():
    described = bare(("two", TwoSamplers())).describe()
    assert list(described) == list(KINDS)
    assert [e.name for e in described["sampler"]] == ["alpha", "beta"]
    assert described["grid"] == []


def test_example_plugin_is_discovered_through_its_entry_point(example_plugin):
    registry = Registry()
    entry = registry.entry("shape", "vase")
    assert entry.provider == "md-plugin-example==0.1.0"
    import numpy as np

    mesh, params = registry.get("shape", "vase")(np.random.default_rng(0))
    assert mesh.is_watertight and mesh.volume > 0
    assert max(mesh.extents) == pytest.approx(0.9)
    assert set(params) >= {"height", "wall"}


def test_example_plugin_listed_by_md_plugins(example_plugin):
    result = run_md("plugins", "--json", pythonpath=example_plugin)
    assert result.returncode == 0, result.stderr
    shapes = {e["name"]: e for e in json.loads(result.stdout)["shape"]}
    assert shapes["vase"]["provider"] == "md-plugin-example==0.1.0"

    hidden = run_md(
        "plugins", "--json", pythonpath=example_plugin, env={"MD_DISABLE_PLUGINS": "vase"}
    )
    assert "vase" not in {e["name"] for e in json.loads(hidden.stdout)["shape"]}


BROKEN = {"md_broken_plugin.py": "import a_module_that_does_not_exist\n"}


def test_broken_plugin_is_a_warning_naming_the_distribution(site_dir):
    write_distribution(site_dir, "md-broken", "0.3.0", {"broken": "md_broken_plugin"}, BROKEN)
    with pytest.warns(PluginLoadWarning, match=r"md-broken==0\.3\.0"):
        registry = Registry().load()
    assert "bcc" in registry.names("grid")
    assert len(registry.warnings) == 1


def test_md_plugins_still_works_with_a_broken_plugin(site_dir):
    write_distribution(site_dir, "md-broken", "0.3.0", {"broken": "md_broken_plugin"}, BROKEN)
    result = run_md("plugins", pythonpath=site_dir)
    assert result.returncode == 0
    warning_lines = [line for line in result.stderr.splitlines() if "md-broken==0.3.0" in line]
    assert len(warning_lines) == 1 and warning_lines[0].startswith("md: warning:")
    assert "bcc" in result.stdout


def test_plugin_failing_inside_its_hook_is_skipped_with_a_warning():
    class Explodes:
        @hookimpl
        def md_register_grids(self, register):
            raise RuntimeError("boom")

    registry = bare(("explodes==1", Explodes()), ("two", TwoSamplers()))
    with pytest.warns(PluginLoadWarning, match="explodes==1.*boom"):
        registry.load()
    assert registry.names("sampler") == ["alpha", "beta"]


def test_md_plugins_json_has_every_kind():
    result = run_md("plugins", "--json")
    assert result.returncode == 0, result.stderr
    payload = json.loads(result.stdout)
    assert list(payload) == list(KINDS)
    for entries in payload.values():
        for entry in entries:
            assert set(entry) == {"name", "provider", "description"}
    assert {"name": "bcc"}.items() <= payload["grid"][0].items()


# deferred factories ------------------------------------------------------------------------


def test_deferred_factory_imports_its_module_on_the_first_call_only(tmp_path, monkeypatch):
    (tmp_path / "md_heavy_for_test.py").write_text(
        "CALLS = []\ndef build(*args, **kwargs):\n    CALLS.append((args, kwargs))\n    return 7\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    factory = Deferred("md_heavy_for_test:build", priority=5, supports=lambda device: False)
    assert "md_heavy_for_test" not in sys.modules
    assert (factory.priority, factory.supports("cpu")) == (5, False)
    assert factory(1, size=2) == 7
    assert sys.modules["md_heavy_for_test"].CALLS == [((1,), {"size": 2})]
    monkeypatch.delitem(sys.modules, "md_heavy_for_test")


@pytest.mark.parametrize("target", ["no_colon", ":name", "module:", "module"])
def test_deferred_factory_target_must_be_module_colon_name(target):
    with pytest.raises(PluginError, match=f"deferred factory {target!r}: write it as"):
        Deferred(target)


@pytest.mark.parametrize(
    ("target", "cause"),
    [("md_no_such_module:make", "ModuleNotFoundError"), ("json:no_such_name", "AttributeError")],
)
def test_deferred_factory_that_cannot_load_is_one_plugin_error(target, cause):
    with pytest.raises(PluginError, match=f"the factory {target} cannot be loaded \\({cause}"):
        Deferred(target)()


def test_pick_reads_deferred_attributes_without_importing():
    class Ranked:
        @hookimpl
        def md_register_extractors(self, register):
            register("low", Deferred("nowhere_low:make", priority=1))
            register("high", Deferred("nowhere_high:make", priority=9))
            register("absent", Deferred("nowhere:make", priority=99, supports=lambda d: False))

    assert bare(("ranked", Ranked())).pick("extractor", "auto", "cpu") == "high"


def test_every_builtin_deferred_factory_loads():
    deferred = [
        entry
        for entries in Registry(entry_points=False).describe().values()
        for entry in entries
        if isinstance(entry.factory, Deferred)
    ]
    assert {e.name for e in deferred} >= {"unet3d", "gnn", "marching-tets", "torch", "warp"}
    for entry in deferred:
        assert callable(entry.factory.load()), entry.name
