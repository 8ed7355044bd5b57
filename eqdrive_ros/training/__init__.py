"""Training: the sample cache, the trainer, distributed set-up."""
