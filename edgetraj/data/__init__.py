"""Stage 1, data: the paper's annotation format, frames, windows and the stop-labelling rule.
Torch-free (an import-linter contract in pyproject.toml holds it)."""
