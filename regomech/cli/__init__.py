"""The command line: the only modules that print or set exit codes."""
