"""`python -m models.feedback`: the command; its code is models/evaluation/feedback.py."""
from models.evaluation.feedback import main

if __name__ == "__main__":
    raise SystemExit(main())
