import subprocess
import sys

import mdcore


def test_every_public_name_resolves_to_its_module_object():
    import importlib

    for module, names in mdcore._LAZY.items():
        for name in names:
            assert getattr(mdcore, name) is getattr(importlib.import_module(module), name)
    assert set(mdcore._LAZY_OWNER) <= set(mdcore.__all__) == set(dir(mdcore)) & set(mdcore.__all__)


def test_unknown_attribute_is_an_attribute_error():
    try:
        mdcore.no_such_thing  # noqa: B018
    except AttributeError as exc:
        assert "no_such_thing" in str(exc)
    else:
        raise AssertionError("expected AttributeError")


def test_import_does_not_load_the_pipeline_modules():
    code = (
        "import sys, mdcore; "
        "print(sorted(m for m in ('trimesh', 'mdcore.fit') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
