"""The ``sgi`` command line: a module per subcommand, and the one module that starts processes."""
