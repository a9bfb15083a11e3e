"""`python -m models.road`: the command; its code is models/evaluation/road.py."""
from models.evaluation.road import main

if __name__ == "__main__":
    raise SystemExit(main())
