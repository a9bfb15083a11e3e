"""A faithful Udacity-style drive.py, in PyTorch, as the benchmark's baseline.

It is what most projects of this field run (udacity/CarND-Behavioral-Cloning-P3 drive.py and
the PyTorch ports of it): python-socketio + eventlet + flask, eventlet's stock WebSocket code
(per-byte unmasking, not patched), PIL to decode the frame, a SimplePIController with Kp 0.1 /
Ki 0.002 and a per-frame integral, `steer` broadcast to every client (skip_sid=True), and plain
torch eager inference with torch's default thread count. Two deliberate differences: it loads
the weights from our checkpoint with weights_only=True (the same weights as our server), and it
listens on 127.0.0.1 instead of all interfaces. NOT for driving: no error handling (a bad frame
raises and gets no reply), like the original.

    python benchmarks/baseline_drivepy.py CHECKPOINT [--port 4567] [--threads N]
"""
import argparse
import base64
import sys
from io import BytesIO
from pathlib import Path

import eventlet
import eventlet.wsgi
import numpy as np
import socketio
import torch
from flask import Flask
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from models.core.checkpoint import load_checkpoint  # noqa: E402

sio = socketio.Server()
app = Flask(__name__)
model = None
spec = None


class SimplePIController:
    def __init__(self, Kp, Ki):
        self.Kp = Kp
        self.Ki = Ki
        self.set_point = 0.
        self.error = 0.
        self.integral = 0.

    def set_desired(self, desired):
        self.set_point = desired

    def update(self, measurement):
        self.error = self.set_point - measurement
        self.integral += self.error
        return self.Kp * self.error + self.Ki * self.integral


controller = SimplePIController(0.1, 0.002)
controller.set_desired(10)


def preprocess(image_array):
    # the typical drive.py crop + resize + normalize, written out by hand (same numbers as the spec)
    import cv2
    img = image_array[spec.crop_top:spec.crop_bottom, spec.crop_left:spec.crop_right]
    if spec.resize_height is not None:
        img = cv2.resize(img, (spec.resize_width, spec.resize_height), interpolation=cv2.INTER_AREA)
    x = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float().unsqueeze(0)
    mean = torch.tensor(spec.mean).view(1, 3, 1, 1)
    std = torch.tensor(spec.std).view(1, 3, 1, 1)
    return (x - mean) / std


@sio.on('telemetry')
def telemetry(sid, data):
    if data:
        speed = data["speed"]
        imgString = data["image"]
        image = Image.open(BytesIO(base64.b64decode(imgString)))
        image_array = np.asarray(image)
        with torch.no_grad():
            steering_angle = float(model(preprocess(image_array)))
        throttle = controller.update(float(speed))
        send_control(steering_angle, throttle)
    else:
        sio.emit('manual', data={}, skip_sid=True)


@sio.on('connect')
def connect(sid, environ):
    print("connect ", sid, flush=True)
    send_control(0, 0)


def send_control(steering_angle, throttle):
    sio.emit("steer", data={'steering_angle': steering_angle.__str__(), 'throttle': throttle.__str__()},
             skip_sid=True)


if __name__ == '__main__':
    parser = argparse.ArgumentParser(description='Remote Driving')
    parser.add_argument('model', type=str, help='checkpoint file')
    parser.add_argument('--port', type=int, default=4567)
    parser.add_argument('--threads', type=int, default=None, help='torch threads (default: torch default)')
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    ckpt = load_checkpoint(args.model)
    model, spec = ckpt.model, ckpt.preprocess
    app = socketio.Middleware(sio, app)
    sock = eventlet.listen(('127.0.0.1', args.port))
    print(f"baseline listening on http://127.0.0.1:{sock.getsockname()[1]}", flush=True)
    eventlet.wsgi.server(sock, app, log_output=False)
