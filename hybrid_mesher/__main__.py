"""``python -m hybrid_mesher``: the same command as ``hybrid-mesh``."""

from __future__ import annotations

from .cli import run

if __name__ == "__main__":
    run()
