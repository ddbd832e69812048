"""Training: configuration, the Trainer, torchrun set-up."""
