"""Command lines: parse flags, refuse bad values by name, call an engine."""
