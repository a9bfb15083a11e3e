"""`python -m models.road_net`: the command; its code is models/evaluation/road_net.py."""
from models.evaluation.road_net import main

if __name__ == "__main__":
    raise SystemExit(main())
