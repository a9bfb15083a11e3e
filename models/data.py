"""`python -m models.data`: the command; its code is models/recordings/data.py."""
from models.recordings.data import main

if __name__ == "__main__":
    raise SystemExit(main())
