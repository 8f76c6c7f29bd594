"""Entry point of the ``dynarend`` command (placeholder, replaced below)."""


def main() -> int:
    """Run the command."""
    return 0
