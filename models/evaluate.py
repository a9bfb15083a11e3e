"""`python -m models.evaluate`: the command; its code is models/evaluation/evaluate.py."""
from models.evaluation.evaluate import main

if __name__ == "__main__":
    raise SystemExit(main())
