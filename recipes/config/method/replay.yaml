# Fine-tuning + a declared memory of stored demos per earlier task, mixed into every batch.
name: replay
options:
  memory_per_task: 2     # demos kept per earlier task (the FSAIL exemption; reported)
  replay_fraction: 0.5   # share of each batch (samples and BC loss) from the memory; null: every seen task weighs the same
