"""The package's Hydra configs (shipped in the wheel); ``CONF_DIR`` is their directory."""

from pathlib import Path

CONF_DIR = str(Path(__file__).resolve().parent)
