"""``python -m md_cli``, as torchrun launches md: ``torchrun ... -m md_cli train ...``."""

from md_cli.main import main

main()
