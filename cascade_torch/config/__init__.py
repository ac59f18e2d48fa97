"""Configuration: where the Hydra configs live, and start-up validation of every command's settings."""
from pathlib import Path

CONF_DIR: str = str(Path(__file__).resolve().parents[2] / "conf")
"""The repository's `conf/` folder: the one source of every default."""
