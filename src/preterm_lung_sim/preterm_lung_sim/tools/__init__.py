"""Developer tools (demo)."""
