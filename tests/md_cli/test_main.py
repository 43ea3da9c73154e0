"""The ``md`` group: version, help, and how errors reach the user."""

from __future__ import annotations

import time

import click
import pytest
from click.testing import CliRunner

import mdcore
from md_cli.commands.bench import BENCH_MODULES
from md_cli.main import MdGroup, build_cli
from md_cli.options import ManyValues
from tests.conftest import modules_after, run_md


def invoke_verb(body):
    """``body`` run as a throw-away verb of the md group, as a user's command line would."""
    cli = build_cli()
    cli.add_command(click.command("verb-for-test")(body))
    try:
        return CliRunner().invoke(cli, ["verb-for-test"])
    finally:
        cli.commands.pop("verb-for-test")


def test_version_and_help():
    result = run_md("--version")
    assert result.returncode == 0 and result.stdout.strip() == f"md, version {mdcore.__version__}"
    help_text = run_md("--help").stdout
    for verb in ("fit", "shapes", "render", "bench", "plugins", "demo"):
        assert f"  {verb}" in help_text


def _verbs(group: click.Group, prefix: str = ""):
    context = click.Context(group)
    for name in group.list_commands(context):
        command = group.get_command(context, name)
        if isinstance(command, click.Group):
            yield from _verbs(command, f"{prefix}{name} ")
        else:
            yield f"{prefix}{name}", command


def test_md_help_waits_for_no_torch_mesh_or_science_library():
    """Verbs import torch, trimesh and scipy (and md bench its timers) when they run, and the
    built-in plugins register deferred factories: md --help took 5.5 s with all of them
    imported, 3.6 s with torch alone; 1.78 s with torch and 0.20 s without on 2026-12-20."""
    start_up = (
        "from md_cli.main import MdGroup, build_cli; build_cli(); import mdcore; mdcore.describe()"
    )
    heavy = ("torch", "trimesh", "scipy", "warp", "onnxruntime", "md_cli.bench.train")
    assert modules_after(start_up, heavy) == []


def test_every_md_bench_verb_is_listed_and_runs_from_its_module():
    bench = build_cli().commands["bench"]
    context = click.Context(bench)
    assert bench.list_commands(context) == sorted(
        module.rsplit(".", 1)[1] for module in BENCH_MODULES
    )
    for name in bench.list_commands(context):
        command = bench.get_command(context, name)
        assert command.name == name and command.help
    assert bench.get_command(context, "nonsense") is None
    result = CliRunner().invoke(build_cli(), ["bench", "nonsense"])
    assert result.exit_code == 2 and "No such command 'nonsense'" in result.output


def test_every_verb_that_writes_names_its_output_out_and_o():
    """One spelling across verbs: a user who typed ``md fit ... --out`` types it everywhere."""
    writers = {}
    for name, command in _verbs(build_cli()):
        for param in command.params:
            flags = set(getattr(param, "opts", ())) | set(getattr(param, "secondary_opts", ()))
            if flags & {"-o", "--out", "--output"}:
                writers[name] = flags
    assert {"fit", "train", "sample", "export", "extract", "render", "shapes"} <= set(writers)
    assert {name for name, flags in writers.items() if not {"-o", "--out"} <= flags} == set()


@pytest.mark.parametrize(
    ("verb", "log"),
    [
        (["sample", "a-run"], "samples.jsonl"),
        (["interpolate", "a-run"], "interpolate.jsonl"),
        (["complete", "a-run", "--mesh", "a.obj"], "complete.jsonl"),
    ],
)
def test_a_folder_of_earlier_results_is_refused_first_and_left_alone(tmp_path, verb, log):
    out = tmp_path / "out"
    out.mkdir()
    (out / log).write_text("earlier\n")
    (out / "sample_0001.obj").write_text("earlier")
    result = CliRunner().invoke(build_cli(), [*verb, "--out", str(out)])
    assert result.exit_code == 1
    assert result.output == (
        f"Error: --out {out} already holds results ({log}); give another --out, or "
        "--overwrite to write over them\n"
    )
    assert sorted(p.name for p in out.iterdir()) == sorted([log, "sample_0001.obj"])
    assert (out / log).read_text() == "earlier\n"
    # with --overwrite the check lets it through, to the next problem: the run is missing
    result = CliRunner().invoke(build_cli(), [*verb, "--out", str(out), "--overwrite"])
    assert result.exit_code == 1 and "a-run" in result.output


def test_md_error_is_one_line_without_traceback():
    def fail():
        raise mdcore.MdError("grid record was fitted on bcc-32 but the checkpoint expects bcc-64")

    result = invoke_verb(fail)
    assert result.exit_code == 1
    assert result.output == (
        "Error: grid record was fitted on bcc-32 but the checkpoint expects bcc-64\n"
    )


def test_a_field_error_names_the_flag_that_set_the_field():
    def fail(free_last: int, field: str) -> None:
        raise mdcore.FieldError(field, free_last, "must be less than steps (4)")

    group = MdGroup("md")
    group.add_command(
        click.Command(
            "complete",
            callback=fail,
            params=[click.Option(["--free-last"], type=int), click.Option(["--field"])],
        )
    )
    result = CliRunner().invoke(group, ["complete", "--free-last", "4", "--field", "free_last"])
    assert (result.exit_code, result.output) == (
        1,
        "Error: --free-last 4: must be less than steps (4)\n",
    )
    # a field no flag of the verb sets is said as the library says it
    result = CliRunner().invoke(group, ["complete", "--free-last", "4", "--field", "other"])
    assert result.output == "Error: other=4: must be less than steps (4)\n"


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (
            ["fit", "--bogus"],
            "No such option '--bogus'. Did you mean '--out'? "
            "Usage: md fit [OPTIONS] INPUTS... ('md fit --help' says more)",
        ),
        (
            ["train", "data", "--steps", "many"],
            "Invalid value for '--steps': 'many' is not a valid integer range. "
            "Usage: md train [OPTIONS] DATA... ('md train --help' says more)",
        ),
        (
            ["bench", "sample", "--bogus"],
            "No such option '--bogus'. Usage: md bench sample [OPTIONS] "
            "('md bench sample --help' says more)",
        ),
        (
            ["--bogus"],
            "No such option '--bogus'. Usage: md [OPTIONS] COMMAND [ARGS]... "
            "('md --help' says more)",
        ),
    ],
    ids=["verb", "value", "nested verb", "group"],
)
def test_a_usage_error_is_one_line_with_exit_code_2(args, expected):
    result = CliRunner().invoke(build_cli(), args, prog_name="md")
    assert (result.exit_code, result.output) == (2, f"Error: {expected}\n")


@pytest.mark.parametrize(
    ("args", "start"),
    [
        ([], "Usage: md [OPTIONS] COMMAND [ARGS]...\n\n  meshdiffusion:"),
        (["bench"], "Usage: md bench [OPTIONS] COMMAND [ARGS]...\n\n  Time a stage"),
    ],
    ids=["md", "nested group"],
)
def test_a_group_alone_still_shows_its_help(args, start):
    result = CliRunner().invoke(build_cli(), args, prog_name="md")
    assert result.output.startswith(start)
    assert "Commands:" in result.output and "Error" not in result.output


@pytest.mark.parametrize(
    ("allocate", "expected"),
    [
        ("torch", "on the CPU (an allocation of 32,768.0 GiB)"),
        ("numpy", "on the CPU (an allocation of 32.0 TiB)"),
        ("cuda", "on the GPU (an allocation of 2.00 GiB)"),
    ],
)
def test_running_out_of_memory_is_one_line(allocate, expected):
    """Real allocations that fail on this machine (32 TiB), and the error torch raises for a
    CUDA allocation that fails (no GPU here), reach the user as one line, exit code 1."""
    import numpy as np
    import torch

    def allocate_too_much():
        if allocate == "torch":
            torch.empty(2**45, dtype=torch.uint8)
        elif allocate == "numpy":
            np.empty(2**45, dtype=np.uint8)
        raise torch.OutOfMemoryError(
            "CUDA out of memory. Tried to allocate 2.00 GiB. GPU 0 has a total capacity of "
            "79.19 GiB of which 1.06 GiB is free."
        )

    result = invoke_verb(allocate_too_much)
    assert result.exit_code == 1
    assert result.output == (
        f"Error: out of memory {expected}; lower --batch or the sizes asked for (--res, "
        "--size, --views, --n), or use a device with more memory; files written before it "
        "are whole\n"
    )


def test_other_runtime_errors_are_not_taken_for_memory():
    def broken():
        raise RuntimeError("mat1 and mat2 shapes cannot be multiplied")

    result = invoke_verb(broken)
    assert isinstance(result.exception, RuntimeError) and "mat1" in str(result.exception)


def test_many_values_option_takes_words_up_to_the_next_option():
    @click.command()
    @click.option("--res", cls=ManyValues, type=int, default=(32,))
    @click.option("--backend", cls=ManyValues, default=("torch",))
    @click.argument("paths", nargs=-1)
    def probe(res, backend, paths):
        click.echo(f"{res} {backend} {paths}")

    runner = CliRunner()
    out = runner.invoke(probe, ["a", "--res", "32", "64", "128", "--backend", "x", "y"]).output
    assert out == "(32, 64, 128) ('x', 'y') ('a',)\n"
    assert runner.invoke(probe, []).output == "(32,) ('torch',) ()\n"
    assert runner.invoke(probe, ["--res", "8", "--res", "16"]).output == "(8, 16) ('torch',) ()\n"


def test_ctrl_c_in_any_verb_is_one_line_and_exit_code_130():
    def interrupt():
        raise KeyboardInterrupt

    result = invoke_verb(interrupt)
    assert (result.exit_code, result.output) == (130, "md: interrupted\n")


def test_ctrl_c_during_start_up_is_held_until_the_imports_are_done():
    import os
    import signal

    from md_cli.main import _ctrl_c_held

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)  # as in a shell
    reached_the_end = False
    try:
        with pytest.raises(KeyboardInterrupt), _ctrl_c_held():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)  # the handler runs here, and must not raise
            reached_the_end = True
        assert reached_the_end
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, previous)
