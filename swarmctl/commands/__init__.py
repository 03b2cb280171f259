"""One module per ``swarmctl`` command group."""
