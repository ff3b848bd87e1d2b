"""``python -m hybrid_mesher``: the same command as ``hybrid-mesh``."""

from __future__ import annotations

from .cli import main

if __name__ == "__main__":
    main(prog_name="hybrid-mesh")
