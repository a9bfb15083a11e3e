"""The model core: the architectures and their registry, preprocessing, checkpoints, export, the
pilot that turns a frame into a steering angle, and the car and frame facts (vehicle, torch-free)."""
