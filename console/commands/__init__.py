"""One module per ``carotid`` sub-command: ``add_arguments(parser)`` and ``run(args) -> int``."""
