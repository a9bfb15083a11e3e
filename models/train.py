"""`python -m models.train`: the command; its code is models/training/train.py."""
from models.training.train import main

if __name__ == "__main__":
    raise SystemExit(main())
