"""`python -m models.dagger`: the command; its code is models/training/dagger.py."""
from models.training.dagger import main

if __name__ == "__main__":
    raise SystemExit(main())
