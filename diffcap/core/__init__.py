"""Shared core: errors, EXR/PNG I/O, atomic writes, TOML configs, run folders, Mitsuba set-up."""
