"""Offline evaluation: the paper's tables (evaluate), the real-frame closed loop, feedback gains,
the calibrated Unity camera and its view synthesis, the road-relative pose of recorded frames,
and the autonomy formula (torch-free)."""
