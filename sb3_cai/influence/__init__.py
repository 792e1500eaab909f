"""The influence core: KL-to-mixture estimates, the Gaussian forward model, the scorer and the trainer."""
