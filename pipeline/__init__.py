"""The framework: project files, artifact store, manifests, the runner, video and mask I/O.

It knows how to run a list of stages but not which stages exist (:mod:`bkind.project` hands it
:data:`stages.STAGES`); nothing here imports :mod:`stages`, :mod:`evaluation` or :mod:`bkind`.
"""

__version__ = "0.1.0"
