"""Drive server for the Udacity self-driving-car simulator (LaksNet paper).

`python -m drive_server --model checkpoints/laksnet.pt` answers the simulator's camera frames
with a steering angle (from the model) and a throttle (from a PI speed controller).
"""
__version__ = "0.1.0"

import warnings as _warnings

# eventlet prints a deprecation banner at import; the Socket.IO pair the simulator can drive
# with (python-socketio 4.6 / engineio 3.13) needs it, so the banner is noise for our users.
_warnings.filterwarnings("ignore", message=r"\s*Eventlet is deprecated")
