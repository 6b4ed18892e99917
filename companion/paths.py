"""Where the shipped files live (the repository checkout, installed editable)."""

from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"
DOCS = ROOT / "docs"


def shipped_config(name: str) -> Path:
    """configs/<name>.toml of the checkout."""
    return CONFIGS / f"{name}.toml"
