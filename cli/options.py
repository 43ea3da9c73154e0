"""Option types shared by several verbs."""

from __future__ import annotations

import click


class ManyValues(click.Option):
    """An option that takes every following word up to the next option: ``--res 32 64 128``.

    Use with ``multiple=True``; the values arrive as a tuple converted by ``type``.
    """

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("multiple", True)
        super().__init__(*args, **kwargs)

    def add_to_parser(self, parser, ctx) -> None:
        super().add_to_parser(parser, ctx)
        for name in self.opts:
            option = parser._long_opt.get(name) or parser._short_opt.get(name)
            if option is None:
                continue
            previous = option.process

            def process(value, state, previous=previous):
                values = [value]
                while state.rargs and not state.rargs[0].startswith("-"):
                    values.append(state.rargs.pop(0))
                for v in values:
                    previous(v, state)

            option.process = process
