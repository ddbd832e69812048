"""The method: geometry, networks, the struct2depth model, its losses, configuration and checkpoint files."""
