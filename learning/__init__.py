"""koopgait learning stages (see DESIGN.md)."""
