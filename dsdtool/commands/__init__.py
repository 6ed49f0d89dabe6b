"""The command modules of the ``dsdtool`` CLI, one per command group, joined in ``dsdtool.cli``.

Each command parses its options, builds its owner's config from the options the user gave
(:func:`~dsdtool.commands.common.build`: an option left out is None and the config's default
applies) and calls one library function. Typer is imported only here and in ``dsdtool.cli``.
"""
