"""Pipeline backbone: project files, artifact store, manifests, runner and the ``bkind`` CLI."""

__version__ = "0.1.0"
