"""The application: the ``bkind`` command line and the wiring of the product's stages.

The framework (:mod:`pipeline`) knows how to load a project, store artifacts and run a list
of stages, but not which stages exist; :mod:`stages` declares them; this package hands the
one to the other (:mod:`bkind.project`) and holds one module per command
(:mod:`bkind.commands`). Nothing in :mod:`pipeline`, :mod:`stages`, :mod:`classifiers` or
:mod:`evaluation` imports it.
"""
