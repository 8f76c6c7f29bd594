"""The ``dynarend`` command (import name ``dynarend_cli``): argument parsing and dispatch only."""
