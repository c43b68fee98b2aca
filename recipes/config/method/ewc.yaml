# Fine-tuning + EWC penalty (diagonal empirical Fisher, normalised to mean 1, accumulated).
name: ewc
options:
  ewc_weight: 1.0
  fisher_batches: 16
  fisher_batch_size: 64
  decay: 1.0
