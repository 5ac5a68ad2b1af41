"""``python -m diffren.export.bench …``: the same as ``diffren bench …``."""
from .cli import main

if __name__ == "__main__":
    raise SystemExit(main())
