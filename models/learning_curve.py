"""`python -m models.learning_curve`: the command; its code is models/training/learning_curve.py."""
from models.training.learning_curve import main

if __name__ == "__main__":
    raise SystemExit(main())
