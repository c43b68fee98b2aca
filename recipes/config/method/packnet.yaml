# PackNet (LIBERO's baseline): after each session prune, retrain, freeze what its tasks keep (docs/fsail.md).
name: packnet
options:
  prune_fraction: 0.5    # share of the elements a session trained that it frees again (least magnitude, per weight matrix)
  retrain_steps: null    # BC steps after pruning (null: a quarter of the session's steps)
  lr: 3.0e-3             # incremental sessions' learning rate (null: session.lr); measured in BENCHMARKS.md ("lora and packnet")
  lookup_margin: 0.0     # > 0: a task pick whose score beats the runner-up by less is counted ambiguous (results.json)
