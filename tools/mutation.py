"""``make mutation``: mutmut on md's numeric core, in a throw-away copy of the tree.

By hand, not in CI: hours for the whole scope, minutes for one module's glob (docs/testing.md
keeps the last runs' times). The copy lays each import package out under its import name
(``plugins/`` as ``md_plugins/`` and so on), so that mutmut's module names (taken from file
paths) are the ones the code is imported as; nothing in the working tree is touched. Each
mutant runs only the tests that reached its function (mutmut's stats run), fastest first,
stopping at the first failure. The report (counts per module, every survivor's diff) is
printed and written to ``<dir>/report.md``; docs/testing.md keeps the last one and says why
each survivor is acceptable.

    python tools/mutation.py [--group NAME ...] [--dir DIR] [--max-children 1] [NAME_GLOB ...]
    python tools/mutation.py --group generative   # issue #55's groups, in one run
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import NamedTuple

REPO = Path(__file__).resolve().parents[1]

#: import package -> folder in the repository
PACKAGES = {
    "mdcore": "mdcore",
    "md_plugins": "plugins",
    "md_cli": "cli",
    "md_exporters": "exporters",
    "md_models": "models",
}


class Group(NamedTuple):
    """A part of the scope that runs in minutes: the modules mutated (module -> the functions,
    mutmut's mangled names as globs, whose mutants run) and the fast, targeted test files
    that may see them (mutmut's stats run finds which of them reach each function)."""

    scope: dict[str, list[str]]
    tests: list[str]


#: the named groups (``--group NAME``); the geometry and fit groups are issue #16's numeric
#: core, the rest the generative half (issue #55). Completion and interpolation train a
#: network and render, so they are groups of their own: in another group's test list every
#: surviving rendering mutant would run them.
GROUPS = {
    "geometry": Group(
        {
            "mdcore/geometry/marching_tets_numpy.py": ["x_*"],
            "mdcore/geometry/extract.py": ["x_*"],
            "md_plugins/extractors/marching_tets_extractor.py": ["xǁMarchingTetsǁextract*"],
            "mdcore/geometry/lattice.py": ["x_*"],
            "mdcore/geometry/hull.py": ["x_*"],
            "mdcore/geometry/surface_points.py": [
                "x_chamfer*",
                "x_one_sided*",
                "x_sample_surface_*",
            ],
        },
        [
            "tests/mdcore/geometry/test_lattice.py",
            "tests/mdcore/geometry/test_hull.py",
            "tests/mdcore/geometry/test_marching_tets_numpy.py",
            "tests/mdcore/geometry/test_surface_points.py",
            "tests/md_plugins/extractors/test_marching_tets.py",
            "tests/md_plugins/extractors/test_marching_tets_reference.py",
        ],
    ),
    "render": Group(
        {"mdcore/render/interpolate.py": ["x_*"], "mdcore/render/screen.py": ["x_*"]},
        [
            "tests/mdcore/render/test_perspective.py",
            "tests/mdcore/render/test_render.py",
            "tests/md_plugins/renderers/test_raster.py",
        ],
    ),
    "records-fit": Group(
        {
            "mdcore/records/record.py": ["x_save_record*", "x_load_record*", "x__state_problem*"],
            "mdcore/fit/fitter.py": ["x_sdf_edge_regulariser*", "x_surface_vertices*"],
        },
        [
            "tests/mdcore/records/test_records.py",
            "tests/mdcore/records/test_record_properties.py",
            "tests/mdcore/fit/test_fit.py",
        ],
    ),
    "samplers": Group(
        {
            "mdcore/diffusion/schedule.py": ["x_*", "xǁNoiseScheduleǁ*"],
            "mdcore/diffusion/arrays.py": ["x_*"],
            "mdcore/diffusion/sampler.py": ["x_*", "xǁSamplerBaseǁ*"],
            "md_plugins/samplers/ddpm.py": ["xǁDDPMSamplerǁ*"],
            "md_plugins/samplers/ddim.py": ["xǁDDIMSamplerǁ*"],
            "md_plugins/samplers/euler_maruyama.py": ["xǁEulerMaruyamaSamplerǁ*"],
            "md_plugins/samplers/dpm_solver.py": ["x_*", "xǁDPMSolverPlusPlusSamplerǁ*"],
        },
        [
            "tests/mdcore/diffusion/test_schedule.py",
            "tests/mdcore/diffusion/test_arrays.py",
            "tests/md_plugins/samplers/test_samplers.py",
            "tests/md_plugins/samplers/test_dpm_solver.py",
        ],
    ),
    "loop": Group(
        {
            "mdcore/diffusion/loop.py": ["x_*"],
            "mdcore/diffusion/generation.py": ["x_*"],
            "mdcore/diffusion/guidance.py": ["x_*"],
        },
        [
            "tests/mdcore/diffusion/test_loop.py",
            "tests/mdcore/diffusion/test_generation.py",
            "tests/mdcore/diffusion/test_guidance.py",
        ],
    ),
    "train": Group(
        {
            "mdcore/train/step.py": ["x_*", "xǁTrainerǁ*"],
            "mdcore/train/ema.py": ["xǁEMAǁ*", "x__averaged*"],
            "mdcore/train/data.py": ["x_epoch_order*", "xǁBatchOrderǁ*"],
        },
        [
            "tests/mdcore/train/test_step.py",
            "tests/mdcore/train/test_step_reference.py",
            "tests/mdcore/train/test_ema.py",
            "tests/mdcore/train/test_data.py",
        ],
    ),
    "checkpoint": Group(
        {"mdcore/train/checkpoint.py": ["x_*"]},
        ["tests/mdcore/train/test_checkpoint.py"],
    ),
    "eval": Group(
        {
            "mdcore/eval/bootstrap.py": ["x_*"],
            "mdcore/eval/validity.py": ["x_*"],
            "mdcore/eval/shapes.py": ["x_*"],
            "mdcore/eval/emd.py": ["x_*"],
            "mdcore/eval/generative.py": ["x_*"],
            "mdcore/eval/surface_quality.py": ["x_*"],
        },
        [
            "tests/mdcore/eval/test_bootstrap.py",
            "tests/mdcore/eval/test_validity.py",
            "tests/mdcore/eval/test_shapes.py",
            "tests/mdcore/eval/test_emd.py",
            "tests/mdcore/eval/test_generative.py",
            "tests/mdcore/eval/test_surface_quality.py",
            "tests/md_cli/commands/test_eval.py",
        ],
    ),
    "completion": Group(
        {"mdcore/diffusion/completion.py": ["x_known_vertices*", "x_view_condition*"]},
        ["tests/mdcore/diffusion/test_completion.py", "tests/md_cli/commands/test_complete.py"],
    ),
    "interpolation": Group(
        {"mdcore/diffusion/interpolation.py": ["x_*"]},
        [
            "tests/mdcore/diffusion/test_interpolation.py",
            "tests/md_cli/commands/test_interpolate.py",
        ],
    ),
    "runtime": Group(
        {  # the network call and its checks (the whole class is ~640 mutants, an hour)
            "md_exporters/runtime.py": [
                "xǁOnnxModelǁ__call__*",
                "xǁOnnxModelǁ_labels*",
                "xǁ_StepNamingǁ*",
                "x_check_output*",
            ]
        },
        [
            "tests/md_exporters/test_runtime.py",
            "tests/md_exporters/test_runtime_checks.py",
            "tests/md_exporters/test_runtime_parity.py",
            "tests/md_exporters/test_families.py",
        ],
    ),
}

#: the groups of issue #55's generative half
GENERATIVE = ("samplers", "loop", "train", "checkpoint", "eval", "completion", "interpolation",
              "runtime")  # fmt: skip

#: too slow to run per mutant (a minute each); the fit's bounds are checked by the others
DESELECT = ["tests/mdcore/fit/test_fit.py::test_fitting_four_times_longer_is_not_worse"]


def chosen(names: list[str]) -> Group:
    """The groups ``names`` as one (every group for none)."""
    scope: dict[str, list[str]] = {}
    tests: list[str] = []
    for name in names or list(GROUPS):
        group = GROUPS[name]
        for module, functions in group.scope.items():
            scope.setdefault(module, []).extend(f for f in functions if f not in scope[module])
        tests += [test for test in group.tests if test not in tests]
    return Group(scope, tests)


def missing_paths(group: Group | None = None) -> list[str]:
    """Modules and test files of ``group`` (default: every group) that are not in the
    repository (a module renamed or a test file moved since this list was written): a run
    would silently skip them."""
    group = group or chosen([])
    missing = []
    for module in group.scope:
        package, _, rest = module.partition("/")
        if not (REPO / PACKAGES.get(package, package) / rest).is_file():
            missing.append(module)
    return missing + [test for test in group.tests if not (REPO / test).is_file()]


def lines(values) -> str:
    return "".join(f"\n    {v}" for v in values)


def prepare(work: Path, group: Group) -> None:
    """A fresh copy of the packages under their import names, the tests, and mutmut's config
    for ``group``."""
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for package, folder in PACKAGES.items():
        if (REPO / folder).is_dir():
            shutil.copytree(REPO / folder, work / package, ignore=ignore)
    shutil.copytree(REPO / "tests", work / "tests", ignore=ignore)
    shutil.copy(REPO / "pyproject.toml", work / "pyproject.toml")  # pytest's settings
    # mutmut copies the packages into mutants/ and imports them from there; the folder must
    # exist before Python starts, or the first import caches it as missing and md's editable
    # install quietly serves the unmutated working tree instead
    (work / "mutants").mkdir()
    packages = [p for p, folder in PACKAGES.items() if (REPO / folder).is_dir()]
    mutated = sorted({module.partition("/")[0] for module in group.scope})
    pytest_args = ["-p", "no:cacheprovider", *(f"--deselect={test}" for test in DESELECT)]
    (work / "setup.cfg").write_text(
        "[mutmut]\n"
        f"source_paths ={lines(mutated)}\n"
        f"also_copy ={lines(p for p in packages if p not in mutated)}\n"
        f"only_mutate ={lines(group.scope)}\n"
        # error messages are checked by the tests that want them; mutating every string
        # would bury the numeric survivors under message survivors
        f"disable_mutation_types ={lines(['string'])}\n"
        f"pytest_add_cli_args_test_selection ={lines(group.tests)}\n"
        f"pytest_add_cli_args ={lines(pytest_args)}\n"
        "timeout_multiplier = 5.0\n"
        "timeout_constant = 30.0\n"
    )


def mutant_globs(group: Group) -> list[str]:
    globs = []
    for path, functions in group.scope.items():
        module = path[: -len(".py")].replace("/", ".")
        globs += [f"{module}.{function}" for function in functions]
    return globs


def statuses(work: Path) -> dict[str, str]:
    """mutant name -> mutmut's status, from ``mutmut results --all true``."""
    out = run_mutmut(work, ["results", "--all", "true"], capture=True).stdout
    found = {}
    for line in out.splitlines():
        name, sep, status = line.strip().rpartition(": ")
        if sep and "__mutmut_" in name:
            found[name] = status
    return found


def run_mutmut(work: Path, args: list[str], capture: bool = False):
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(work / "mutants"))
    env.setdefault("MD_CACHE_DIR", str(work / "cache"))
    mutmut = Path(sys.executable).with_name("mutmut")
    return subprocess.run(
        [str(mutmut), *args], cwd=work, env=env, text=True, capture_output=capture, check=False
    )


def in_scope(name: str, globs: list[str]) -> bool:
    from fnmatch import fnmatch

    return any(fnmatch(name, g) for g in globs)


def report(work: Path, globs: list[str], seconds: float, workers: int) -> str:
    found = {k: v for k, v in statuses(work).items() if in_scope(k, globs)}
    by_module: dict[str, Counter] = defaultdict(Counter)
    for name, status in found.items():
        by_module[name.rpartition(".")[0]][status] += 1
    kinds = sorted({s for c in by_module.values() for s in c})
    total = Counter(found.values())
    out = [
        f"mutmut {mutmut_version()} on {len(found)} mutants in {seconds / 60:.0f} min "
        f"({workers} worker{'s' if workers > 1 else ''}): "
        + ", ".join(f"{total[k]} {k}" for k in kinds),
        "",
        "| module | " + " | ".join(kinds) + " |",
        "| --- |" + " --- |" * len(kinds),
    ]
    for module in sorted(by_module):
        out.append(f"| {module} | " + " | ".join(str(by_module[module][k]) for k in kinds) + " |")
    survivors = sorted(k for k, v in found.items() if v != "killed")
    out += ["", f"{len(survivors)} not killed:", ""]
    for name in survivors:
        diff = run_mutmut(work, ["show", name], capture=True).stdout.strip().splitlines()
        changed = [x for x in diff if x.startswith(("+", "-")) and not x.startswith(("+++", "---"))]
        out.append(f"* `{name}` ({found[name]}): " + " / ".join(f"`{c}`" for c in changed))
    return "\n".join(out) + "\n"


def mutmut_version() -> str:
    from importlib.metadata import version

    return version("mutmut")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dir", type=Path, help="default: build/mutation/<groups>")
    parser.add_argument("--max-children", type=int, default=1)
    parser.add_argument("--report-only", action="store_true", help="report the last run")
    parser.add_argument(
        "--group",
        action="append",
        default=[],
        choices=[*GROUPS, "generative"],
        help="a named part of the scope, repeatable; generative: the groups of the "
        "generative half (default: every group)",
    )
    parser.add_argument("names", nargs="*", help="mutant name globs within the groups")
    args = parser.parse_args()
    names = [g for name in args.group for g in (GENERATIVE if name == "generative" else [name])]
    group = chosen(names)
    if missing := missing_paths(group):
        print(f"tools/mutation.py names missing files: {', '.join(missing)}", file=sys.stderr)
        return 2
    work = (args.dir or REPO / "build" / "mutation" / ("-".join(args.group) or "all")).resolve()
    globs = args.names or mutant_globs(group)
    if not args.report_only:
        began = time.time()
        prepare(work, group)
        done = run_mutmut(work, ["run", "--max-children", str(args.max_children), *globs])
        if done.returncode != 0:
            print(f"mutmut run exited {done.returncode}", file=sys.stderr)
            return done.returncode
        (work / "seconds").write_text(f"{time.time() - began:.0f} {args.max_children}\n")
    timing = work / "seconds"
    fields = timing.read_text().split() if timing.is_file() else []
    if len(fields) != 2:
        # a run of before 2026-12-20 wrote the seconds alone; its worker count is unknown
        print(
            f"{work} holds no finished run of this tool; run it without --report-only",
            file=sys.stderr,
        )
        return 2
    text = report(work, globs, float(fields[0]), int(fields[1]))
    (work / "report.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
