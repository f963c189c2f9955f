"""File output: atomic writes and image files."""
