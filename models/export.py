"""`python -m models.export`: the command; its code is models/core/export.py."""
from models.core.export import main

if __name__ == "__main__":
    raise SystemExit(main())
