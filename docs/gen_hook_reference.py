"""Rewrite the generated hook reference in docs/plugins.md from mdcore/hookspecs.py.

Run after changing a hook spec: ``python docs/gen_hook_reference.py``.
"""

from pathlib import Path

from mdcore.hookspecs import hook_reference

START, END = "<!-- hook-reference:start -->", "<!-- hook-reference:end -->"


def main() -> None:
    path = Path(__file__).with_name("plugins.md")
    text = path.read_text()
    head, rest = text.split(START, 1)
    _, tail = rest.split(END, 1)
    path.write_text(f"{head}{START}\n{hook_reference()}{END}{tail}")


if __name__ == "__main__":
    main()
