"""koopgait perception stages (see DESIGN.md)."""
