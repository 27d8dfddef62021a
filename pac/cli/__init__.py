"""The command line: ``pac COMMAND``. One module per command (``add_arguments``, ``run``)."""
