"""One module per ``bkind`` command: ``add_arguments(parser)`` and ``run(args) -> int``.

Heavy imports (torch, OpenCV, the stages) stay inside ``run`` so that ``bkind --help`` is
fast; :data:`bkind.cli.COMMANDS` lists the commands.
"""
