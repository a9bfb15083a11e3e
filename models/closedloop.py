"""`python -m models.closedloop`: the command; its code is models/evaluation/closedloop.py."""
from models.evaluation.closedloop import main

if __name__ == "__main__":
    raise SystemExit(main())
