"""koopgait fusion stages (see DESIGN.md)."""
