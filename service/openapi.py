"""Write ``openapi.json`` from the app: ``python -m service.openapi [PATH]``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from viik.service.app import create_app
from viik.service.settings import Settings

__all__ = ["openapi_document", "main"]

DEFAULT_PATH = Path(__file__).resolve().parent.parent / "openapi.json"


def openapi_document() -> str:
    """The spec as committed: sorted keys, two-space indent, trailing newline."""
    app = create_app(Settings(log_requests=False))
    return json.dumps(app.openapi(), indent=2, sort_keys=True) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    path = Path(argv[0]) if argv else DEFAULT_PATH
    path.write_text(openapi_document())
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
