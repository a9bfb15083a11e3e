"""python -m drive_server --model checkpoints/laksnet.pt"""
import sys

from drive_server.cli import main

if __name__ == "__main__":
    sys.exit(main())
