"""Training: the data set and its augmentation, the disk-backed frame cache, the training loop
(resumable, data-parallel) and its learning curve."""
