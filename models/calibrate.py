"""`python -m models.calibrate`: the command; its code is models/evaluation/calibrate.py."""
from models.evaluation.calibrate import main

if __name__ == "__main__":
    raise SystemExit(main())
