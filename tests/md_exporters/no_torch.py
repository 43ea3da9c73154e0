"""Run the torch-free runtime's command line in a process where importing torch fails.

    python no_torch.py [--import MODULE] -- RUNTIME ARGS...

A meta-path finder refuses ``torch`` and its submodules before anything else is imported, so
a torch import anywhere (md_exporters, mdcore, a plugin) raises ModuleNotFoundError.
``--import MODULE`` imports MODULE first: the tests use it to show the blocker bites.
"""

from __future__ import annotations

import importlib
import importlib.abc
import sys


class NoTorch(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ModuleNotFoundError(f"torch is blocked in this process ({name})", name=name)
        return None


def main(argv: list[str]) -> int:
    if "torch" in sys.modules:
        raise SystemExit("torch was imported before the blocker was installed")
    sys.meta_path.insert(0, NoTorch())
    split = argv.index("--")
    options, runtime_args = argv[:split], argv[split + 1 :]
    if options[:1] == ["--import"]:
        importlib.import_module(options[1])
    from md_exporters.runtime import main as runtime_main

    status = runtime_main(runtime_args)
    leaked = sorted(m for m in sys.modules if m == "torch" or m.startswith("torch."))
    if leaked:
        raise SystemExit(f"torch modules got imported: {leaked}")
    return status


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
